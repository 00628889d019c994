"""First run: the compile notice comes before numba's first real compile (never on a cache hit),
a long compile ticks, and the warm-up marker follows the kernel sources."""

from __future__ import annotations

import os
import time

from cablepose.firstrun import COMPILING, compile_notice, heartbeat, is_warm, mark_warm, ticker, warm_marker


def test_compile_notice_fires_once_before_a_real_compile_and_not_on_a_compiled_call():
    import numba

    @numba.njit(cache=False)
    def f(x):
        return x + 1

    said = []
    with compile_notice(said.append, every_s=60.0) as fired:
        assert f(1) == 2 and f(2) == 3  # one compile, then a compiled call
        assert fired == [True]
    assert said == [COMPILING]
    said.clear()
    with compile_notice(said.append) as fired:
        assert f(3) == 4  # already compiled: nothing to say
    assert said == [] and fired == [False]


def test_ticker_says_the_elapsed_time_of_a_long_block_and_nothing_for_a_short_one():
    said = []
    with ticker(said.append, every_s=0.2):
        time.sleep(0.9)
    assert len(said) >= 3 and all(m.startswith(COMPILING) and m.endswith(" s\r") for m in said[:-1])
    assert said[-1].startswith(COMPILING + ": done in")
    said.clear()
    with ticker(said.append, every_s=5.0):
        pass
    assert said == []


def test_warm_marker_follows_the_sources_and_the_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    src = tmp_path / "kernels.py"
    src.write_text("x = 1\n")
    m = warm_marker("dk-none", [str(src)])
    assert m.parent == tmp_path / "cache" and not is_warm(m)
    mark_warm(m)
    assert is_warm(m) and warm_marker("dk-none", [str(src)]) == m
    assert warm_marker("smooth-none", [str(src)]) != m  # another mode
    os.utime(src, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert warm_marker("dk-none", [str(src)]) != m  # an edited kernel source: warm up again


def test_compile_notice_ticks_while_a_compile_runs():
    import numba

    @numba.njit(cache=False)
    def g(x):
        return x * 2

    said = []
    with compile_notice(said.append, every_s=0.01) as fired:
        assert g(2) == 4  # a compile of well over 10 ms
    ticks = [m for m in said if m.endswith(" s\r")]
    assert fired == [True] and said[0] == COMPILING and ticks and said[-1].endswith(" s in all")


def test_heartbeat_says_the_stage_while_nothing_is_written_and_restores_the_streams():
    import sys

    said: list[str] = []
    out, err = sys.stdout, sys.stderr
    with heartbeat(said.append, every_s=0.2, tty=True) as say:
        time.sleep(0.3)  # no stage yet: nothing to say
        assert said == []
        say("solving 10 rows")
        time.sleep(1.0)  # silent: the heartbeat speaks for the stage
        ticks = [m for m in said if m.endswith("\r")]
        assert ticks and all(m.startswith("solving 10 rows: ") for m in ticks)
        say("writing x.parquet")
        n = len(said)
        for _ in range(20):  # a stream that keeps writing (a progress bar) is never interrupted
            print("bar", file=sys.stderr, end="\r")
            time.sleep(0.01)
        assert all(not m.startswith("writing") or not m.endswith("\r") for m in said[n:])
    assert (sys.stdout, sys.stderr) == (out, err)
    assert said[0] == "solving 10 rows" and "writing x.parquet" in said


def test_heartbeat_on_a_terminal_shows_the_pending_text_at_once_and_while_nothing_is_written():
    said: list[str] = []
    with heartbeat(said.append, every_s=0.2, tty=True, pending="starting") as say:
        assert said == ["starting\r"]  # the first output comes before any work (or import)
        time.sleep(0.5)
        assert len(said) >= 2 and all(m.startswith("starting: ") and m.endswith(" s\r") for m in said[1:])
        say.pending("loading GTSAM")  # a transient status, said at once
        assert said[-1] == "loading GTSAM\r"
        say("read 10 rows")
        n = len(said)
        say.pending("ignored once a stage was said")
        assert len(said) == n


def test_heartbeat_into_a_file_writes_sparse_full_lines_and_nothing_before_the_first_stage():
    said: list[str] = []
    with heartbeat(said.append, every_s=0.2, tty=False, pending="starting") as say:
        time.sleep(0.5)
        assert said == []  # no pending text into a file: a refused input stays one line
        say("solving 10 rows")
        time.sleep(1.05)  # silent: lines after 0.2 s, then 0.4 s, 0.8 s ... of silence
    ticks = said[1:]
    assert said[0] == "solving 10 rows" and 1 <= len(ticks) <= 3
    assert all(m.startswith("solving 10 rows: still working (") and not m.endswith("\r") for m in ticks)


def test_progress_printer_rewrites_one_status_line_on_a_terminal_and_drops_it_into_a_file(capsys):
    from cablepose.cli.common import progress_printer

    say = progress_printer(False, tty=True)
    say("compiling: 1 s\r")
    say("compiling: 2 s\r")
    say("done")
    say("tick\r")
    say.finish()
    assert capsys.readouterr().err == "\r\x1b[Kcompiling: 1 s\r\x1b[Kcompiling: 2 s\r\x1b[Kdone\n\r\x1b[Ktick\r\x1b[K"
    say = progress_printer(False, tty=False)
    say("compiling: 1 s\r")
    say("done")
    say.finish()
    assert capsys.readouterr().err == "done\n"
    assert progress_printer(True) is None


def test_a_compile_runs_with_the_garbage_collector_on_and_its_state_is_restored():
    import gc

    import numba

    @numba.njit(cache=False)
    def h(x):
        return x - 1

    collections = []

    def count(phase, info):
        if phase == "stop":
            collections.append(info["generation"])

    gc.disable()  # as a solver's hot loop does
    gc.callbacks.append(count)
    try:
        with compile_notice(lambda _m: None, every_s=60.0):
            assert h(3) == 2
            assert not gc.isenabled()  # off again after the compile, as the loop left it
    finally:
        gc.callbacks.remove(count)
        gc.enable()
    assert collections  # the compile's garbage was collected while it ran
