"""cablepose serve as a process: UDP on loopback (replies, counters, SIGTERM), JSON lines on
stdin/stdout equal to estimate --mode dk, random datagrams never kill it; the C client compiles
with the system cc and talks to it."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cablepose.cli import main
from cablepose.serve.client import ServeClient
from cablepose.serve.protocol import encode_request

ROOT = Path(__file__).resolve().parents[1]
CHANNELS = ["l1", "l2", "l3", "l4", "sigma1", "sigma2", "sigma3", "sigma4", "roll", "pitch", "yaw"]


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("srv") / "paper.csv"
    assert main(["simulate", "--duration", "4", "--errors", "table3_gaussian", "--seed", "11", "--out", str(p),
                 "--quiet"]) == 0
    return p


def _cablepose(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "cablepose", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _start_udp(*extra):
    proc = _cablepose("serve", "--port", "0", "--idle-timeout", "60", *extra)
    line = proc.stderr.readline()  # the ready line names the port
    assert "listening on udp 127.0.0.1:" in line, line
    port = int(line.split("127.0.0.1:")[1].split()[0])
    return proc, port


def test_udp_replies_counters_and_sigterm(log_path):
    frame = pd.read_csv(log_path)
    Z = frame[CHANNELS].to_numpy()
    proc, port = _start_udp("--budget-ms", "50")
    try:
        with ServeClient(port=port, timeout_s=5.0) as c:
            replies = [c.request(i + 1, float(frame.t[i]), Z[i]) for i in range(50)]
            assert all(r is not None for r in replies)
            assert [r.seq for r in replies] == list(range(1, 51))
            assert all(r.status in ("itc5_residuals", "itc2_step", "itc3_gradient") for r in replies)
            err = np.abs(np.array([r.xyz_rpy[:3] for r in replies]) - frame[["gt_x", "gt_y", "gt_z"]].to_numpy()[:50])
            assert err.max() < 0.02
            dup = c.request(50, float(frame.t[49]), Z[49])  # the last packet again: its reply again
            assert dup.seq == 50 and "duplicate" in dup.flag_names()
            old = c.request(10, float(frame.t[9]), Z[9])  # seen earlier: dropped (no reply)
            assert old is None or old.seq != 10
            ooo = c.request(60, float(frame.t[5]), Z[5])  # new seq, old time: answered, no pose
            assert ooo.status == "out_of_order" and np.isnan(ooo.xyz_rpy).all()
            c.sock.send(b"garbage")
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0
    last = err.strip().splitlines()[-1]
    assert "received 54" in last and "answered 52" in last and "malformed 1" in last and "duplicate 2" in last
    assert "out_of_order 1" in last and f"signal {int(signal.SIGTERM)}" in last


def test_random_datagrams_do_not_kill_the_process(log_path):
    proc, port = _start_udp()
    rng = np.random.default_rng(3)
    frame = pd.read_csv(log_path)
    z = frame[CHANNELS].to_numpy()[0]
    try:
        with ServeClient(port=port, timeout_s=5.0) as c:
            for k in range(2000):
                if k % 50 == 0:
                    time.sleep(0.05)  # paced: a flood would overflow the socket buffer (the kernel drops those)
                if k % 2:
                    c.sock.send(rng.bytes(int(rng.integers(0, 300))))
                else:
                    c.sock.send(encode_request(int(rng.integers(0, 2**63)), float(rng.normal() * 1e3),
                                               z * rng.choice([1.0, np.nan, np.inf, 1e300], size=z.size)))
            r = None  # the server still answers a good packet (once through its backlog)
            for k in range(30):
                r = c.request(2**63 + k, 1e12 + k, z)
                if r is not None:
                    break
            assert r is not None and r.seq >= 2**63
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0
    last = err.strip().splitlines()[-1]
    counts = dict(kv.rsplit(" ", 1) for kv in last.split(": ", 1)[1].split(" (")[0].split(", "))
    assert int(counts["received"]) == 2001 + k
    assert int(counts["received"]) == int(counts["answered"]) + int(counts["dropped"])
    assert int(counts["internal_error"]) == 0


def test_json_lines_replay_equals_estimate_dk(log_path, tmp_path):
    est_path = tmp_path / "est.parquet"
    frame = pd.read_csv(log_path)
    plain = tmp_path / "no_tensions.csv"  # protocol version 1 carries no tensions (no slack rule)
    frame.drop(columns=[c for c in frame.columns if c.startswith("tau")]).to_csv(plain, index=False)
    # serve has no statics rows (statics auto needs later rows): it equals the DK without them
    assert main(["estimate", str(plain), "--mode", "dk", "--no-statics", "--out", str(est_path), "--quiet"]) == 0
    est = pd.read_parquet(est_path)
    lines = []
    for i, row in enumerate(frame[["t", *CHANNELS]].itertuples(index=False)):
        vals = [None if not np.isfinite(v) else float(v) for v in row[1:]]
        lines.append(json.dumps({"seq": i + 1, "t": float(row[0]), "values": vals}))
    lines.insert(5, "{not json")  # answered with an error line, counted
    proc = subprocess.run([sys.executable, "-m", "cablepose", "serve", "--transport", "stdio", "--budget-ms", "10000"],
                          input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = [json.loads(s) for s in proc.stdout.splitlines()]
    assert out[5]["status"] == "malformed"
    poses = [o for o in out if "pose" in o]
    assert len(poses) == len(frame)
    X = np.array([[np.nan if o["pose"][k] is None else o["pose"][k] for k in ("x", "y", "z", "roll", "pitch", "yaw")]
                  for o in poses])
    np.testing.assert_allclose(X, est[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(), rtol=0, atol=1e-9,
                               equal_nan=True)
    assert [o["status"] for o in poses] == list(est["status"].astype(str))
    assert "malformed 1" in proc.stderr.strip().splitlines()[-1]


@pytest.mark.skipif(shutil.which("cc") is None, reason="no system C compiler (cc)")
def test_c_client_compiles_and_records_replies(log_path, tmp_path):
    exe = tmp_path / "serve_client"
    cc = subprocess.run(["cc", "-O2", "-std=c11", "-Wall", "-Wextra", "-Werror", f"-I{ROOT / 'include'}",
                         str(ROOT / "examples" / "serve_client.c"), "-o", str(exe), "-lm"], capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    frame = pd.read_csv(log_path).iloc[:100]
    small = tmp_path / "small.csv"
    frame.to_csv(small, index=False)
    proc, port = _start_udp("--budget-ms", "50")
    try:
        out = tmp_path / "replies.csv"
        run = subprocess.run([str(exe), str(small), str(out), str(port), "4"], capture_output=True, text=True,
                             timeout=120, env={**os.environ})
        assert run.returncode == 0, run.stderr
        rep = pd.read_csv(out)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert len(rep) >= 95  # a reply later than the next row's due time is counted lost by the example
    assert set(rep["status"]) <= {0, 2, 3}  # ITC 5, 3, 2: solutions
    err = np.abs(rep[["x", "y", "z"]].to_numpy() - frame.set_index("t").loc[rep["t"], ["gt_x", "gt_y", "gt_z"]].to_numpy())
    assert err.max() < 0.02
    assert (rep["rtt_s"] > 0).all() and (rep["std_vx"] > 0).all()


def test_realtime_option_parses_and_falls_back_with_one_warning(monkeypatch, capsys):
    """--realtime [PRIO]: 80 without a value, 1-99 or a usage error; a scheduler or memory lock the
    system refuses is one warning line each, never an error (checked without changing this
    process's scheduling: the system calls are replaced by refusals)."""
    import argparse

    from cablepose.cli import build_parser
    from cablepose.cli.serve import _realtime_setup
    from cablepose.serve import realtime

    parse = build_parser("serve").parse_args
    assert parse(["serve"]).realtime is None
    assert parse(["serve", "--realtime"]).realtime == realtime.DEFAULT_PRIORITY == 80
    assert parse(["serve", "--realtime", "42"]).realtime == 42
    for bad in ("0", "100", "high"):
        with pytest.raises(SystemExit):
            parse(["serve", "--realtime", bad])
    capsys.readouterr()

    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime, "lock_memory", lambda: "mlockall refused: Operation not permitted")
    args = argparse.Namespace(cpu=None, gc="on", busy_poll=False, realtime=42)
    desc = _realtime_setup(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("cablepose serve: warning: --realtime") for e in err), err
    assert "SCHED_FIFO is not permitted" in err[0] and "normal scheduler" in err[0]
    assert "memory not locked" in err[1]
    assert "SCHED_FIFO" not in desc and "locked" not in desc
    done, warn = realtime.apply(120)  # outside SCHED_FIFO's range: refused before any system call
    assert done == [] and "outside" in warn[0]
    # granted, with --busy-poll and the kernel's default throttling: one warning naming it
    monkeypatch.setattr(realtime, "apply", lambda prio: ([f"SCHED_FIFO {prio}", "memory locked"], []))
    for throttle, n_warn in (((950000, 1000000), 1), (None, 0)):
        monkeypatch.setattr(realtime, "rt_throttle", lambda t=throttle: t)
        desc = _realtime_setup(argparse.Namespace(cpu=None, gc="on", busy_poll=True, realtime=42))
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == n_warn and "SCHED_FIFO 42" in desc and "busy poll" in desc
        assert all("50 ms of every 1 s" in e and "sched_rt_runtime_us 950000" in e for e in err), err


def test_realtime_serve_answers_under_sched_fifo(log_path):
    """Where SCHED_FIFO is permitted (root here), `serve --realtime 10` says so on its ready line
    and answers packets as usual; elsewhere it warns and answers anyway."""
    proc = _cablepose("serve", "--port", "0", "--idle-timeout", "60", "--realtime", "10", "--max-packets", "20")
    warnings = []
    line = proc.stderr.readline()
    while line.startswith("cablepose serve: warning: --realtime"):
        warnings.append(line)
        line = proc.stderr.readline()
    assert "listening on udp 127.0.0.1:" in line, line
    assert ("SCHED_FIFO 10" in line) == (not warnings), (line, warnings)
    port = int(line.split("127.0.0.1:")[1].split()[0])
    frame = pd.read_csv(log_path)
    got = []
    with ServeClient(port=port, timeout_s=5.0) as c:
        for i, row in enumerate(frame[CHANNELS].to_numpy()[:20]):
            r = c.request(i + 1, float(frame["t"].iloc[i]), row)
            got.append(r is not None and np.isfinite(r.xyz_rpy).all())
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and all(got)
    assert "received 20, answered 20" in err


def test_default_scheduling_takes_sched_fifo_where_permitted_and_reports_the_fallback(monkeypatch, capsys):
    """No --realtime and no --no-realtime: SCHED_FIFO 80 without the memory lock where the system
    permits it, with the watchdog; where it refuses, the normal scheduler said on the ready line
    and no warning; --no-realtime and --busy-poll never try (the system calls are replaced here, so
    this process's scheduling does not change)."""
    import argparse

    from cablepose.cli import build_parser
    from cablepose.cli.serve import _realtime_setup
    from cablepose.serve import realtime

    parse = build_parser("serve").parse_args
    a = parse(["serve"])
    assert a.realtime is None and a.no_realtime is False
    assert parse(["serve", "--no-realtime"]).no_realtime is True
    with pytest.raises(SystemExit):  # one or the other
        parse(["serve", "--realtime", "--no-realtime"])
    capsys.readouterr()
    calls = []
    monkeypatch.setattr(realtime, "lock_memory", lambda: calls.append("mlockall"))
    monkeypatch.setattr(realtime, "watchdog", lambda *a, **k: "watchdog 0.2 s")

    def ns(**kw):
        return argparse.Namespace(**{"cpu": None, "gc": "on", "busy_poll": False, "realtime": None,
                                     "no_realtime": False, **kw})

    def refuse(*_):
        calls.append("sched_setscheduler")
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    desc = _realtime_setup(ns())
    assert capsys.readouterr().err == ""  # the fallback is said on the ready line, not warned
    assert "normal scheduler (SCHED_FIFO is not permitted" in desc and calls == ["sched_setscheduler"]
    granted = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: granted.append(param.sched_priority))
    desc = _realtime_setup(ns())
    assert granted == [realtime.DEFAULT_PRIORITY] and "SCHED_FIFO 80 (default" in desc and "watchdog 0.2 s" in desc
    assert "mlockall" not in calls and capsys.readouterr().err == ""  # no memory lock by default
    granted.clear()
    assert "normal scheduler (--no-realtime)" in _realtime_setup(ns(no_realtime=True))
    assert "normal scheduler (--busy-poll" in _realtime_setup(ns(busy_poll=True))
    assert granted == []  # neither tried
    # started under SCHED_FIFO 90 already (chrt -f 90): kept, not lowered to 80
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(90))
    assert "SCHED_FIFO 90 (set by the caller, kept)" in _realtime_setup(ns()) and granted == []


WATCHDOG_CHILD = """
import os, sys, time
from cablepose.serve import realtime
why = realtime.set_fifo(10)
if why:
    print("refused", why)
    sys.exit(0)
print(realtime.watchdog(0.05), flush=True)
t0 = time.thread_time()
while time.thread_time() - t0 < 0.5:  # half a second of CPU without sleeping
    pass
print("policy", os.sched_getscheduler(0) == os.SCHED_FIFO, flush=True)
"""


def test_watchdog_puts_a_runaway_real_time_process_back_under_the_normal_scheduler():
    """Where SCHED_FIFO is permitted, a process that spins 0.5 s without sleeping is demoted by
    the watchdog after 0.05 s (RLIMIT_RTTIME, SIGXCPU) and says so once; elsewhere set_fifo says
    why not."""
    done = subprocess.run([sys.executable, "-c", WATCHDOG_CHILD], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    out = done.stdout.split()
    if out[0] == "refused":
        assert "SCHED_FIFO" in done.stdout
        return
    assert done.stdout.splitlines()[0] == "watchdog 0.05 s"
    assert "policy False" in done.stdout  # back under the normal scheduler
    assert done.stderr.count("without sleeping: back to the normal scheduler") == 1, done.stderr


def _fifo_permitted() -> bool:
    """Whether a child process here may take SCHED_FIFO 80 (this process's scheduling is not touched)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


#: CAP_SYS_NICE dropped for the child (root keeps SCHED_FIFO otherwise): the refused case, where setpriv exists
_NO_NICE = ["setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice"]


def test_client_setup_default_fifo_or_one_notice_and_the_opt_outs(monkeypatch):
    """The shipped clients' scheduling (cablepose.serve.realtime.client_setup): by default SCHED_FIFO
    80 without the memory lock, with the watchdog, and no output; refused, one notice line and the
    normal scheduler; --no-realtime never tries; --realtime PRIO locks the memory and warns for
    each refusal; a real-time policy the caller set is kept (the system calls are replaced here, so
    this process's scheduling does not change)."""
    import io

    from cablepose.serve import realtime

    calls = []
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(realtime, "watchdog", lambda *a, **k: calls.append("watchdog") or "watchdog 0.2 s")
    monkeypatch.setattr(realtime, "lock_memory", lambda: calls.append("mlockall"))
    monkeypatch.setattr(realtime, "set_fifo", lambda prio: calls.append(prio))
    err = io.StringIO()
    desc = realtime.client_setup(stream=err, who="serve_client")
    assert desc == "SCHED_FIFO 80 (default where permitted), watchdog 0.2 s" and err.getvalue() == ""
    assert calls == [80, "watchdog"]  # no memory lock by default
    calls.clear()
    assert realtime.client_setup(None, True, stream=err) == "normal scheduler (--no-realtime)" and calls == []
    assert realtime.client_setup(42, stream=err) == "SCHED_FIFO 42, memory locked, watchdog 0.2 s" and calls == [42, "mlockall",
                                                                                                  "watchdog"]
    assert err.getvalue() == ""
    calls.clear()
    refused = "SCHED_FIFO is not permitted (needs root, CAP_SYS_NICE or an rtprio limit)"
    monkeypatch.setattr(realtime, "set_fifo", lambda prio: calls.append(prio) or refused)
    assert realtime.client_setup(stream=err, who="serve_client") == "normal scheduler" and calls == [80]
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("serve_client: notice: SCHED_FIFO is not permitted")
    assert "normal scheduler" in lines[0] and "--no-realtime" in lines[0]
    err = io.StringIO()
    monkeypatch.setattr(realtime, "lock_memory", lambda: "mlockall refused: Operation not permitted")
    assert realtime.client_setup(42, stream=err, who="c") == "normal scheduler"
    lines = err.getvalue().splitlines()
    assert len(lines) == 2 and all(x.startswith("c: warning: --realtime") for x in lines), lines
    calls.clear()
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(90))
    assert realtime.client_setup(stream=err) == "SCHED_FIFO 90 (set by the caller, kept)" and calls == []


def _silent_port():
    """A bound UDP socket that never answers (the clients' scheduling does not need replies)."""
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s, s.getsockname()[1]


@pytest.mark.skipif(shutil.which("cc") is None, reason="no system C compiler (cc)")
def test_c_client_takes_sched_fifo_by_default_and_says_which(log_path, tmp_path):
    """The C example: SCHED_FIFO 80 by default where permitted (its summary line says so, nothing on
    stderr), else one notice line and the normal scheduler; --no-realtime stays there silently;
    with CAP_SYS_NICE dropped (setpriv, where it exists) the default falls back with one notice
    and the replay still runs."""
    exe = tmp_path / "serve_client"
    cc = subprocess.run(["cc", "-O2", "-std=c11", "-Wall", "-Wextra", "-Werror", f"-I{ROOT / 'include'}",
                         str(ROOT / "examples" / "serve_client.c"), "-o", str(exe), "-lm"], capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    small = tmp_path / "small.csv"
    pd.read_csv(log_path).iloc[:10].to_csv(small, index=False)
    sock, port = _silent_port()
    try:
        def client(*opts, prefix=()):
            return subprocess.run([*prefix, str(exe), *opts, str(small), str(tmp_path / "r.csv"), str(port), "4"],
                                  capture_output=True, text=True, timeout=60)

        run = client()
        assert run.returncode == 0, run.stderr
        assert run.stdout.startswith("10 packets sent, 10 replies lost (")
        if _fifo_permitted():
            assert "(SCHED_FIFO 80 (default where permitted)" in run.stdout and run.stderr == "", run
        else:
            assert run.stderr.count("\n") == 1 and run.stderr.startswith("serve_client: notice: SCHED_FIFO is not")
            assert "(normal scheduler)" in run.stdout
        run = client("--no-realtime")
        assert run.returncode == 0 and "(normal scheduler (--no-realtime))" in run.stdout and run.stderr == ""
        run = client("--realtime", "0")
        assert run.returncode == 2 and "priority 1-99" in run.stderr
        if shutil.which("setpriv") and subprocess.run([*_NO_NICE, "true"]).returncode == 0:
            run = client(prefix=_NO_NICE)
            assert run.returncode == 0 and "10 replies lost (normal scheduler)" in run.stdout, run
            assert run.stderr.count("\n") == 1 and "notice: SCHED_FIFO is not permitted" in run.stderr, run.stderr
    finally:
        sock.close()


def test_python_example_client_takes_sched_fifo_by_default_and_says_which(log_path, tmp_path):
    """examples/serve_client.py: the same default as the C example (its summary line names the
    scheduling); with CAP_SYS_NICE dropped (setpriv), one notice line and the normal scheduler."""
    small = tmp_path / "small.csv"
    pd.read_csv(log_path).iloc[:10].to_csv(small, index=False)
    sock, port = _silent_port()
    example = str(ROOT / "examples" / "serve_client.py")
    try:
        def client(*opts, prefix=()):
            return subprocess.run([*prefix, sys.executable, example, str(small), "--out", str(tmp_path / "r.csv"),
                                   "--port", str(port), *opts], capture_output=True, text=True, timeout=120)

        if shutil.which("setpriv") and subprocess.run([*_NO_NICE, "true"]).returncode == 0:
            run = client(prefix=_NO_NICE)
            assert run.returncode == 0 and "10 packets, all lost (normal scheduler)" in run.stdout, run
            notes = [x for x in run.stderr.splitlines() if x.startswith("serve_client: ")]
            assert len(notes) == 1 and notes[0].startswith("serve_client: notice: SCHED_FIFO is not permitted"), notes
        run = client()
        assert run.returncode == 0, run.stderr
        want = "(SCHED_FIFO 80 (default where permitted)" if _fifo_permitted() else "(normal scheduler)"
        assert want in run.stdout, run
        run = client("--no-realtime")
        assert run.returncode == 0 and "all lost (normal scheduler (--no-realtime))" in run.stdout, run
    finally:
        sock.close()
