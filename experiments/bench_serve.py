"""Benchmark of ``cablepose serve`` (issue 22): a separate client process replays a log at 1 kHz over
UDP on loopback and records every reply.

Log: the swing (winches locked, free two-axis swing) simulated at 1 kHz, lengths and swivels on
every row, the AHRS at 100 Hz and 10 ms behind the encoders (``--errors`` table3_gaussian by
default; ``realistic`` for SPEC section 10). Runs, each with a fresh server and client process:

- ``dk``: the default estimator (per-sample DK, as ``estimate --mode dk``, each stream's last
  reading held for 1.5 of its periods, ``--hold-ms auto``, its sigma grown with its age) with the
  default scheduling (SCHED_FIFO 80 where permitted, no memory lock; the client under the normal
  scheduler);
- ``nort``: the same with ``--no-realtime`` (the normal scheduler; with ``--baseline-rev`` a
  revision from before the SCHED_FIFO default runs its default there);
- ``nohold``: DK with ``--hold-ms 0`` (a missing reading is missing, as in ``estimate``: 9 rows
  in 10 have no AHRS);
- ``arrive``: DK holding the last AHRS reading for 11 ms and using it as it arrives;
- ``comp``: the same with the 10 ms AHRS delay declared: the reading is moved to the encoders'
  time by the motion model and the pose predicted to the control instant;
- ``window``: the fixed-lag window (lag 0.2 s; one compiled call per packet,
  serve/window_stream.py; its in-process time stage by stage, with a same-run baseline
  revision: experiments/profile_window_stream.py; beside ``SlidingWindow.add``:
  experiments/bench_window_stream.py);
- ``delay``: the default with the AHRS delay declared (``--delay-ms attitude=10``);
- ``gcon``: DK with the cyclic GC left on (``--gc on``; the default freezes it after the warm-up);
- ``busy``: DK with ``--busy-poll``; ``pinned``: DK with ``--busy-poll --cpu 1`` and the client
  pinned to CPU 0 (the two processes never share a core);
- real time (``--rt-priority``, default 80): ``fifo``: DK with ``--realtime`` and the client under
  the same SCHED_FIFO priority with its memory locked; ``rt``: the same, server on CPU 1 and
  client on CPU 0; ``rtbusy``: ``rt`` with ``--busy-poll``.

Every scheduling has its echo, run the same way (the same CPUs and priority, the echo spinning
where serve does): ``echo_busy``, ``echo_pinned``, ``echo_fifo``, ``echo_rt``, ``echo_rtbusy``, so
that each DK run is read beside the transport's floor under the same scheduling.

``arrive`` and ``comp`` run at two control instants: the encoders' time t and t + 10 ms. Same-run
baseline: the round trip of a bare UDP echo server in Python (the transport's floor). Figures:
round trip p50 / p99 / max (client clock), the server's solve time, lost replies (never came),
replies later than 1 ms, the server's counters, and the pose error against the truth at the
control instant.

    python experiments/bench_serve.py [--duration 60] [--errors table3_gaussian] [--runs echo,dk,arrive,comp,window]
    python experiments/bench_serve.py --duration 60 --runs echo,dk,nohold,delay,gcon,busy,pinned
    python experiments/bench_serve.py --duration 60 --runs echo,window
    python experiments/bench_serve.py --duration 60 --runs echo,dk,echo_rt,rt     # as root: the real-time pair
    python experiments/bench_serve.py --duration 60 --runs echo,dk,nort --baseline-rev main --pairs 2   # paired

``--baseline-rev REV`` runs every selected run also with the package of git revision REV (server,
client and echo alike), interleaved base / now ``--pairs`` times, rows named ``base:RUN``.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import markdown_table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def simulate(path: Path, duration: float, errors: str, seed: int) -> None:
    subprocess.run([PY, "-m", "cablepose", "simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100",
                    "--ahrs-latency-ms", "10", "--duration", str(duration), "--errors", errors, "--seed", str(seed),
                    "--out", str(path), "--quiet"], check=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ECHO = """
import os, socket, sys, time
port, prio, cpu, busy = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", port))
from cablepose.serve.protocol import REPLY_SIZE
pad = bytes(REPLY_SIZE)
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
if prio > 0:  # the scheduling of serve --realtime (same module)
    from cablepose.serve.realtime import apply
    for w in apply(prio)[1]:
        print("warning:", w, file=sys.stderr, flush=True)
print("listening", flush=True)
if busy:
    s.setblocking(False)
    last = time.perf_counter()
    while time.perf_counter() - last < 30:
        try:
            data, a = s.recvfrom(65536)
        except BlockingIOError:
            continue
        last = time.perf_counter()
        s.sendto(b"CPPO\\x01\\x00\\x00\\x0b" + data[8:16] + pad[16:], a)
else:
    s.settimeout(30)
    try:
        while True:
            data, a = s.recvfrom(65536)
            s.sendto(b"CPPO\\x01\\x00\\x00\\x0b" + data[8:16] + pad[16:], a)
    except socket.timeout:
        pass
"""

#: the client process under a given scheduling: CPU pinning and (prio > 0) the same real-time
#: settings as the server's --realtime, then the example client itself
CLIENT = """
import os, runpy, sys
prio, cpu = int(sys.argv[1]), int(sys.argv[2])
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
if prio > 0:
    from cablepose.serve.realtime import apply
    for w in apply(prio)[1]:
        print("warning:", w, file=sys.stderr, flush=True)
sys.argv = sys.argv[3:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def run(log: Path, workdir: Path, name: str, serve_args: list[str], offset_ms: float | None, echo: bool = False,
        rt: int = 0, cpus: tuple[int, int] | None = None, busy: bool = False, env: dict | None = None):
    """One run: a fresh server (the echo, or serve with ``serve_args``) and client. ``rt`` > 0: the
    client (and the echo) under SCHED_FIFO at rt with the memory locked; ``cpus``: (server, client)
    CPUs to pin to; ``busy``: the echo spins on its socket (serve: --busy-poll in serve_args);
    ``env``: the processes' environment (a baseline revision's package: server, client and echo)."""
    port = free_port()
    if echo:
        srv = subprocess.Popen([PY, "-c", ECHO, str(port), str(rt), str(cpus[0] if cpus else -1), "1" if busy else "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        srv.stdout.readline()
    else:
        srv = subprocess.Popen([PY, "-m", "cablepose", "serve", "--port", str(port), "--idle-timeout", "30",
                                *serve_args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        line = srv.stderr.readline()
        while line.startswith("cablepose serve: warning"):
            print(f"{name}: {line.strip()}", file=sys.stderr, flush=True)
            line = srv.stderr.readline()
        if "listening" not in line:
            raise RuntimeError(f"{name}: server did not start: {line}{srv.stderr.read()}")
    out = workdir / f"{name}.parquet"
    cmd = [PY, "-c", CLIENT, str(rt), str(cpus[1] if cpus else -1), str(REPO / "examples" / "serve_client.py"),
           str(log), "--out", str(out), "--port", str(port)]
    if offset_ms is not None:
        cmd += ["--control-offset-ms", str(offset_ms)]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    for w in done.stderr.splitlines():
        if w.startswith("warning"):
            print(f"{name} client: {w}", file=sys.stderr, flush=True)
    _, err = srv.communicate(timeout=60)
    counters = err.strip().splitlines()[-1] if err.strip() else ""
    return pd.read_parquet(out), counters


def truth_at(frame: pd.DataFrame, tq: np.ndarray) -> np.ndarray:
    t = frame["t"].to_numpy()
    cols = ["gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"]
    return np.stack([np.interp(tq, t, np.unwrap(frame[c].to_numpy()) if k >= 3 else frame[c].to_numpy())
                     for k, c in enumerate(cols)], axis=1)


def pose_errors(rep: pd.DataFrame, truth: np.ndarray, skip_s: float = 1.0):
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

    X = rep[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
    ok = np.isfinite(X).all(axis=1) & (rep["t"].to_numpy() >= rep["t"].iloc[0] + skip_s)
    pos = 100 * np.linalg.norm(X[ok, :3] - truth[ok, :3], axis=1)
    ori = np.rad2deg(rotation_angle_between(rotation_from_rpy(X[ok, 3:]), rotation_from_rpy(truth[ok, 3:])))
    return pos.mean(), ori.mean(), int(ok.sum())


def summary(name: str, rep: pd.DataFrame, counters: str, truth: np.ndarray | None) -> dict:
    rtt = rep["rtt_s"].to_numpy()
    got = np.isfinite(rtt)
    if not got.any():
        return {"run": name, "packets": len(rep), "lost": len(rep), "counters": counters.replace("cablepose serve: ", "")}
    row = {"run": name, "packets": len(rep), "lost": int((~got).sum()),
           "rtt_p50_ms": 1e3 * np.percentile(rtt[got], 50), "rtt_p99_ms": 1e3 * np.percentile(rtt[got], 99),
           "rtt_max_ms": 1e3 * rtt[got].max(), "later_than_1ms": int((rtt[got] > 1e-3).sum())}
    sol = rep["solve_s"].to_numpy()
    if np.isfinite(sol).any():
        row.update(solve_p50_ms=1e3 * np.nanpercentile(sol, 50), solve_p99_ms=1e3 * np.nanpercentile(sol, 99),
                   solve_max_ms=1e3 * np.nanmax(sol))
        # the round trips over 2 ms: did the server compute that long (its own receipt-to-reply time), or
        # did the packet wait (in a socket, for a CPU: the round trip minus the server's time)?
        slow = got & (rtt > 2e-3)
        row.update(over_2ms=int(slow.sum()),
                   over_2ms_solve_max_ms=1e3 * float(np.nanmax(sol[slow])) if slow.any() else np.nan,
                   over_2ms_waited_min_ms=1e3 * float(np.nanmin(rtt[slow] - sol[slow])) if slow.any() else np.nan)
    if truth is not None:
        ok_status = rep["status"].isin(["itc5_residuals", "itc4_residual_norm", "itc3_gradient", "itc2_step",
                                        "smoothed"]).mean()
        p, o, n = pose_errors(rep, truth)
        row.update(pos_err_cm=p, ori_err_deg=o, rows_with_pose=n, solutions=f"{100 * ok_status:.1f}%")
    row["counters"] = counters.replace("cablepose serve: ", "")
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--errors", default="table3_gaussian")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", default=None, help="use this 1 kHz log instead of simulating one")
    p.add_argument("--runs", default="echo,dk,arrive,comp,window")
    p.add_argument("--out", default=None, help="also write the table as markdown")
    p.add_argument("--baseline-rev", default=None, help="also run each selected run with the package as committed "
                   "at this git revision (server, client and echo; e.g. main), interleaved with the working tree's: "
                   "base, now, base, now, ... (--pairs), so that both see the same load")
    p.add_argument("--pairs", type=int, default=1, help="with --baseline-rev: this many (base, now) pairs per run")
    p.add_argument("--rt-priority", type=int, default=80, help="SCHED_FIFO priority of the real-time runs (fifo, rt, "
                   "rtbusy and their echoes; default 80)")
    a = p.parse_args(argv)
    runs = a.runs.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        log = Path(a.log) if a.log else work / "swing1k.parquet"
        if not a.log:
            simulate(log, a.duration, a.errors, a.seed)
        frame = pd.read_parquet(log)
        t = frame["t"].to_numpy()
        rows = []
        P = str(a.rt_priority)
        # (name, serve options, control offset ms, echo, client/echo SCHED_FIFO priority, (server, client) CPUs, echo spins)
        plan = [("echo", [], None, True, 0, None, False), ("dk", [], None, False, 0, None, False),
                ("nort", ["--no-realtime"], None, False, 0, None, False),
                ("nohold", ["--hold-ms", "0"], None, False, 0, None, False)]
        for off in (None, 10.0):
            tag = "" if off is None else "@t+10ms"
            plan.append((f"arrive{tag}", ["--hold-ms", "11", "--no-compensation"], off, False, 0, None, False))
            plan.append((f"comp{tag}", ["--hold-ms", "11", "--delay-ms", "attitude=10"], off, False, 0, None, False))
        plan += [("window", ["--mode", "window", "--lag", "0.2"], None, False, 0, None, False),
                 ("delay", ["--delay-ms", "attitude=10"], None, False, 0, None, False),
                 ("gcon", ["--gc", "on"], None, False, 0, None, False),
                 ("echo_busy", [], None, True, 0, None, True), ("busy", ["--busy-poll"], None, False, 0, None, False),
                 ("echo_pinned", [], None, True, 0, (1, 0), True),
                 ("pinned", ["--busy-poll", "--cpu", "1"], None, False, 0, (1, 0), False),
                 # real time: server and client (or echo and client) under SCHED_FIFO, memory locked
                 ("echo_fifo", [], None, True, a.rt_priority, None, False),
                 ("fifo", ["--realtime", P], None, False, a.rt_priority, None, False),
                 ("echo_rt", [], None, True, a.rt_priority, (1, 0), False),
                 ("rt", ["--realtime", P, "--cpu", "1"], None, False, a.rt_priority, (1, 0), False),
                 ("echo_rtbusy", [], None, True, a.rt_priority, (1, 0), True),
                 ("rtbusy", ["--realtime", P, "--cpu", "1", "--busy-poll"], None, False, a.rt_priority, (1, 0), False)]
        base_env = None
        if a.baseline_rev:
            from bench_common import revision_env

            base_env = revision_env(a.baseline_rev)
        sides = [("", None)] if base_env is None else [("base:", base_env), ("", None)] * max(1, a.pairs)
        for name, args, off, echo, rt, cpus, busy in plan:
            if name.split("@")[0] not in runs:
                continue
            for side, env in sides:
                t0 = time.perf_counter()
                # a revision from before the default SCHED_FIFO has no --no-realtime: its default is that
                side_args = [x for x in args if x != "--no-realtime"] if env is not None else args
                rep, counters = run(log, work, (side + name).replace("@", "_").replace(":", "_"), side_args, off, echo,
                                    rt, cpus, busy, env)
                truth = None if echo else truth_at(frame, t + (0.0 if off is None else off / 1000.0))
                rows.append(summary(side + name, rep, counters, truth))
                print(f"{side + name}: {time.perf_counter() - t0:.0f} s: {rows[-1]}", file=sys.stderr, flush=True)
    table = pd.DataFrame(rows)
    pd.set_option("display.width", 250)
    pd.set_option("display.max_columns", 30)
    pd.set_option("display.max_colwidth", 400)
    print(f"swing, {a.duration:g} s at 1 kHz, AHRS 100 Hz with 10 ms latency, errors {a.errors}, seed {a.seed}; "
          f"load average at the end {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
          + (f"; base: = revision {a.baseline_rev}" if a.baseline_rev else ""))
    print(table.drop(columns=["counters"]).to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for r in rows:
        print(f"{r['run']}: {r['counters']}")
    by = {r["run"]: r for r in rows}
    for tag in ("", "@t+10ms"):
        if f"arrive{tag}" in by and f"comp{tag}" in by:
            A, C = by[f"arrive{tag}"], by[f"comp{tag}"]
            print(f"compensation at the control instant {'t' if not tag else 't + 10 ms'}: position "
                  f"{A['pos_err_cm'] / C['pos_err_cm']:.2f}x, orientation {A['ori_err_deg'] / C['ori_err_deg']:.2f}x "
                  f"better than the readings as they arrive")
    if a.out:
        cells = [[f"{v:.3f}" if isinstance(v, float) else str(v) for v in row] for row in table.itertuples(index=False)]
        Path(a.out).write_text(markdown_table(list(table.columns), cells) + "\n")  # (no tabulate dependency)
    return 0


if __name__ == "__main__":
    sys.exit(main())
