"""The README (a short user path) and the docs/ pages it links stay true: the quick start, the
first session, the Python examples, the run-configuration and own-log examples; every docs page
is reachable from the README; no commit hash or "this round" wording in user docs."""

import re
import runpy
import shlex
import tomllib
import types
from pathlib import Path

from cablepose.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
DOCS = README.parent / "docs"


def _section(text: str, title: str) -> str:
    return text.split(f"## {title}", 1)[1].split("\n## ", 1)[0]


def test_quick_start_has_exactly_two_commands_and_the_test_command_is_ci():
    text = README.read_text()
    quick = _section(text, "Quick start")
    commands = re.findall(r"```bash\n(.*?)```", quick, re.S)[0].strip().splitlines()
    assert len(commands) == 2
    assert commands[0].startswith("python3.11 -m venv .venv") and commands[0].endswith("cablepose demo")
    assert "pytest" in commands[1] and '".[test]"' in commands[1]
    assert quick.index("cd ") < quick.index("```bash")  # where to run them is said first
    assert "source .venv/bin/activate" in quick
    ci = (README.parent / ".ci" / "run").read_text()
    assert "pip install --quiet \".[test]\"" in ci and "python -m pytest -q" in ci


def test_demo_output_in_the_readme_is_what_the_demo_prints(capsys):
    expected = re.findall(r"```text\n(demo: .*?)```", _section(README.read_text(), "Quick start"), re.S)[0]
    assert main(["demo", "--quiet"]) == 0
    out = capsys.readouterr().out

    got, want = out.strip().splitlines(), expected.strip().splitlines()
    assert got[0] == want[0] and re.fullmatch(r"2000 samples in [\d.]+ s \([\d.]+ ms per sample\)", got[1])

    def counts(lines):  # status lines: name -> count
        return {m.group(1): int(m.group(2)) for ln in lines if (m := re.fullmatch(r"  (\w[\w ]*?) +(\d+)", ln))}

    c_got, c_want = counts(got), counts(want)
    assert set(c_got) <= set(c_want) | {"rows with flags"} and abs(c_got["itc5_residuals"] - c_want["itc5_residuals"]) <= 40
    assert abs(c_got["solved"] - c_want["solved"]) <= 20

    def mean_pos(lines):
        return float(re.search(r"position mean ([\d.]+) cm", lines[-1]).group(1))

    assert abs(mean_pos(got) - mean_pos(want)) <= 0.1 * mean_pos(want)  # the README's figure still holds


def test_no_reference_to_documents_outside_the_repository():
    from cablepose.cli import build_parser

    text = README.read_text()
    assert "SPEC" not in text
    parser = build_parser()
    helps = [parser.format_help()] + [sp.format_help() for sp in parser._subparsers._group_actions[0].choices.values()]
    for h in helps:
        assert "SPEC" not in h
        assert "README" not in h  # a pip user has no README: the help says what to do itself
    top = " ".join(helps[0].split())
    assert "Mech. Mach. Theory 199 (2024) 105690" in top  # "the paper", "eq. 18", "Table 3" have a reference
    for h in helps[1:]:
        flat = " ".join(h.split())
        if "zeta_0" in flat:
            import numpy as np
            from cablepose.solvers.termination import PAPER_INITIAL_GUESS as z0

            assert "zeta_0: " + " ".join(f"{v:.4f}" for v in z0[:3]) in flat
            assert "zeta_0: " + " ".join(f"{v:.2f}" for v in np.rad2deg(z0[3:])) in flat


def test_every_option_has_help_text():
    from cablepose.cli import build_parser

    parser = build_parser()
    for name, sp in parser._subparsers._group_actions[0].choices.items():
        for action in sp._actions:
            assert action.help, f"cablepose {name} {action.option_strings or action.dest} has no help text"


def test_command_line_examples_run(tmp_path, monkeypatch, capsys):
    """The first-session commands (smaller: 300 samples) and the run-configuration example."""
    monkeypatch.chdir(tmp_path)
    block = re.findall(r"```bash\n(.*?)```", _section(README.read_text(), "A first session"), re.S)[0]
    for line in block.strip().splitlines():
        argv = shlex.split(line.replace("--samples 4000", "--samples 300"))
        assert argv[0] == "cablepose"
        assert main(argv[1:]) == 0, line
    cli = (DOCS / "cli.md").read_text()
    cfg = re.findall(r"```toml\n(.*?)```", _section(cli, "Run configuration"), re.S)[0]
    tomllib.loads(cfg)
    Path("run.toml").write_text(cfg)
    assert main(["estimate", "run.parquet", "--config", "run.toml", "--k-sigma", "2", "--out", "est.parquet"]) == 0


def _run_python_blocks(texts, tmp_path):
    # Each block runs on its own script; it sees the previous blocks' variables (a block may
    # continue the one before) but not their imports, so a block that forgets an import fails.
    names: dict = {}
    i = 0
    for text in texts:
        for code in re.findall(r"```python\n(.*?)```", text, re.S):
            script = tmp_path / f"snippet_{i}.py"
            i += 1
            script.write_text(code)
            names = {k: v for k, v in runpy.run_path(str(script), init_globals=names).items()
                     if not isinstance(v, types.ModuleType) and not k.startswith("__")}
    return i


def test_python_examples_and_the_foreign_log_example_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--samples", "300", "--errors", "realistic", "--out", "run.parquet"]) == 0
    own = (DOCS / "your-own-log.md").read_text()
    assert _run_python_blocks([README.read_text(), (DOCS / "api.md").read_text(), own], tmp_path) >= 4
    block = re.findall(r"```bash\n(.*?)```", own, re.S)[0]
    for line in block.strip().splitlines():
        argv = shlex.split(line.split("#")[0])
        assert main(argv[1:]) == 0, line
    out = capsys.readouterr().out
    assert "absolute pose error" in out


def test_readme_is_short_and_every_docs_page_is_reachable():
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    pages = sorted(p.name for p in DOCS.glob("*.md"))
    assert {"cli.md", "estimation.md", "smoothing.md", "calibration.md", "your-own-log.md", "evaluation.md",
            "simulator.md", "api.md", "experiments.md", "architecture.md"} <= set(pages)
    linked = set(re.findall(r"\(docs/([\w-]+\.md)\)", text))
    assert linked == set(pages), set(pages) ^ linked
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        assert (README.parent / target).exists(), target


def test_no_commit_hash_or_round_wording_in_user_docs():
    hexword = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
    for p in [README, *DOCS.glob("*.md")]:
        text = p.read_text()
        assert not hexword.search(text), (p.name, hexword.search(text).group(0))
        assert "this round" not in text.lower() and "previous round" not in text.lower(), p.name
