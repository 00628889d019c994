"""The README's quick start and Python examples stay true."""

import re
import runpy
from pathlib import Path

from cablepose.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"


def test_quick_start_has_exactly_two_commands_and_the_test_command_is_ci():
    text = README.read_text()
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = re.findall(r"```bash\n(.*?)```", quick, re.S)[0].strip().splitlines()
    assert len(commands) == 2
    assert commands[0].endswith("cablepose demo") and "pytest" in commands[1]
    ci = (README.parent / ".ci" / "run").read_text()
    assert "pip install --quiet \".[test]\"" in ci and "python -m pytest -q" in ci


def test_python_examples_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--samples", "300", "--errors", "realistic", "--out", "run.parquet"]) == 0
    code = "\n".join(re.findall(r"```python\n(.*?)```", README.read_text(), re.S))
    script = tmp_path / "snippets.py"
    script.write_text(code)
    runpy.run_path(str(script))
