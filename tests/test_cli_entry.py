"""The program's entry (``python -m cablepose``, the console script): the exit code of the command,
every output flushed and every file complete although the process ends with ``os._exit``; the
heavy imports frozen out of the garbage collector only in the command's own process."""

from __future__ import annotations

import gc
import subprocess
import sys

import pandas as pd

from cablepose.cli import main
from cablepose.cli.common import OWN_PROCESS
from cablepose.firstrun import FREEZE_AFTER_COMPILE


def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "cablepose", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def test_entry_exit_codes_and_flushed_output(tmp_path):
    p = _run("--version")
    assert p.returncode == 0 and p.stdout.startswith("cablepose ")
    p = _run("estimate", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "e.parquet"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "missing.csv" in p.stderr
    assert "\r" not in p.stderr  # no status line into a pipe


def test_entry_writes_complete_tables_before_it_ends(tmp_path):
    log, est = tmp_path / "run.parquet", tmp_path / "est.csv"
    p = _run("simulate", "--samples", "150", "--seed", "2", "--out", str(log))
    assert p.returncode == 0, p.stderr
    p = _run("estimate", str(log), "--out", str(est))
    assert p.returncode == 0, p.stderr
    assert p.stdout.rstrip().endswith(f"wrote {est}")  # the last line of stdout arrived
    assert "read 150 rows" in p.stderr and "\r\x1b[K" not in p.stderr  # stage lines, no terminal status line
    table = pd.read_csv(est)
    assert len(table) == 150 and table["solved"].any()


def test_main_with_arguments_leaves_the_garbage_collector_alone(tmp_path, capsys):
    frozen = gc.get_freeze_count()
    assert main(["estimate", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "e.parquet")]) == 2
    assert OWN_PROCESS == [False] and FREEZE_AFTER_COMPILE == [False] and gc.get_freeze_count() == frozen
    assert "missing.csv" in capsys.readouterr().err
