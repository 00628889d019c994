"""``cablepose serve --mode window`` in process (issue 22): per-packet time of the streaming window
(serve/window_stream.StreamWindow, one compiled call per sample) against the window it replaces
(SlidingWindow.add per sample, the previous serve path), same run, same log, same server, plus
pose errors against the truth.

Log: the swing at 1 kHz, lengths and swivels every row, the AHRS at 100 Hz 10 ms behind
(as experiments/bench_serve.py). Runs through ``Server.handle_packet`` (decode, packet rules,
estimator step, encode; no socket) after the server's warm-up, ``serve --mode window --lag 0.2``
plus ``--serve-args``:

- ``stream``: the served window (the default);
- ``window``: the same server with the estimator's window swapped for a ``SlidingWindow``;
- ``dk``: ``serve`` defaults (per-sample DK), for the pose error;
- baseline: decode + encode of a fixed reply alone (the protocol's floor).

Time: wall (perf_counter) and this thread's CPU time (what the load cannot inflate: the q worker
thread is not counted, its waits are). Pose error (cm / deg, rows after the first second) against
the truth at the sample time; for ``stream`` also its difference from ``window`` in units of the
window's std. ``--offline`` adds ``estimate --mode window`` (the fixed-lag smoothed rows, not causal).

    python experiments/bench_window_stream.py [--duration 20] [--runs stream,window,dk] [--offline]
"""

from __future__ import annotations

import argparse
import gc
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PY = sys.executable


def simulate(path: Path, duration: float, errors: str, seed: int) -> None:
    subprocess.run([PY, "-m", "cablepose", "simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100",
                    "--ahrs-latency-ms", "10", "--duration", str(duration), "--errors", errors, "--seed", str(seed),
                    "--out", str(path), "--quiet"], check=True)


def build(serve_args: list[str]):
    from cablepose.cli import build_parser
    from cablepose.cli.serve import serve_settings
    from cablepose.models.robot import load_robot
    from cablepose.serve.estimator import StreamEstimator
    from cablepose.serve.server import Server

    args = build_parser("serve").parse_args(["serve", *serve_args])
    robot = load_robot(args.robot)
    est = StreamEstimator(robot, serve_settings(args, robot))
    est.warm_up()
    return robot, est, Server(est, late_s=args.late_ms / 1000.0)


def pct(x_ns: np.ndarray) -> str:
    us = x_ns / 1e3
    return f"p50 {np.percentile(us, 50):.0f} / p99 {np.percentile(us, 99):.0f} / max {us.max():.0f} us"


def errors(X, truth, ok):
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

    ok = ok & np.isfinite(X).all(axis=1)
    pos = 100 * np.linalg.norm(X[ok, :3] - truth[ok, :3], axis=1)
    ori = np.rad2deg(rotation_angle_between(rotation_from_rpy(X[ok, 3:]), rotation_from_rpy(truth[ok, 3:])))
    return pos.mean(), ori.mean()


def std_units(Xa, Ca, Xb):
    from cablepose.models.lie import so3_log
    from cablepose.models.rotations import rotation_from_rpy

    ok = np.isfinite(Xa).all(axis=1) & np.isfinite(Xb).all(axis=1) & np.isfinite(Ca).all(axis=(1, 2))
    Xa, Xb, Ca = Xa[ok], Xb[ok], Ca[ok]
    dp = np.linalg.norm(Xa[:, :3] - Xb[:, :3], axis=1) / np.sqrt(np.trace(Ca[:, 3:, 3:], axis1=1, axis2=2))
    dr = np.linalg.norm(so3_log(np.einsum("nji,njk->nik", rotation_from_rpy(Xa[:, 3:]), rotation_from_rpy(Xb[:, 3:]))),
                        axis=1) / np.sqrt(np.trace(Ca[:, :3, :3], axis1=1, axis2=2))
    return dp, dr


def run(name, serve_args, packets, swap_window=False):
    from cablepose.serve.protocol import decode_reply

    robot, est, server = build(serve_args)
    if swap_window:  # the previous serve path: SlidingWindow.add per sample
        from cablepose.smoothing.window import SlidingWindow

        s = est.s
        est.window.close()
        est.window = SlidingWindow(robot, s.lag_s, sensors=s.sensors, initial=s.initial, init_termination=est.term,
                                   loss=s.loss)
    N = len(packets)
    ns = np.empty(N, dtype=np.int64)
    cpu = np.empty(N, dtype=np.int64)
    X = np.full((N, 6), np.nan)
    C = np.full((N, 6, 6), np.nan)
    flags = np.zeros(N, dtype=np.int64)
    gc.collect()
    gc.freeze()  # as serve does after its warm-up (--gc freeze, the default)
    for i, pk in enumerate(packets):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        out = server.handle_packet(pk, time.perf_counter())
        ns[i] = time.perf_counter_ns() - t0
        cpu[i] = time.thread_time_ns() - c0
        if out is not None:
            r = decode_reply(out)
            X[i], C[i], flags[i] = r.xyz_rpy, r.covariance, r.flags
    gc.unfreeze()
    waits = getattr(est.window, "psd_waits", None)
    if est.window is not None and hasattr(est.window, "close"):
        est.window.close()
    counters = server.counters.line() + (f"; q updates waited for: {waits}" if waits is not None else "")
    return dict(name=name, ns=ns, cpu=cpu, X=X, C=C, flags=flags, counters=counters)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--errors", default="table3_gaussian")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", default=None, help="use this 1 kHz log instead of simulating one")
    p.add_argument("--runs", default="stream,window,dk")
    p.add_argument("--serve-args", default="", help="more options of 'cablepose serve' for the window runs")
    p.add_argument("--offline", action="store_true", help="also estimate --mode window on the log")
    a = p.parse_args(argv)
    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot
    from cablepose.serve.protocol import FLAG_BITS, decode_request, encode_reply, encode_request

    runs = a.runs.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(a.log) if a.log else Path(tmp) / "swing1k.parquet"
        if not a.log:
            simulate(log_path, a.duration, a.errors, a.seed)
        robot = load_robot()
        log = read_log(log_path, robot)
        offline = None
        if a.offline:
            import cablepose

            offline = cablepose.estimate(log_path, mode="window", lag=0.2)
    packets = [encode_request(i + 1, float(t), z) for i, (t, z) in enumerate(zip(log.t, log.measurements))]
    N = len(packets)
    truth = log.ground_truth
    after = log.t >= log.t[0] + 1.0
    wargs = ["--mode", "window", "--lag", "0.2", *shlex.split(a.serve_args)]
    res = {}
    for name in ("window", "stream", "dk"):
        if name in runs:
            t0 = time.perf_counter()
            res[name] = run(name, wargs if name != "dk" else [], packets, swap_window=name == "window")
            print(f"{name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    # baseline: the protocol alone
    from cablepose.serve.protocol import Reply

    r0 = Reply(seq=0, status="smoothed", t_pose=0.0, horizon_s=0.0, solve_s=0.0, iterations=0, flags=0, used=0,
               dropped=0, xyz_rpy=np.zeros(6), covariance=np.eye(6), n_channels=robot.n_channels)
    base = np.empty(N, dtype=np.int64)
    for i, pk in enumerate(packets):
        t0 = time.perf_counter_ns()
        decode_request(pk)
        encode_reply(r0)
        base[i] = time.perf_counter_ns() - t0
    print(f"swing, {N} packets at 1 kHz (AHRS 100 Hz, 10 ms late), window lag 0.2 s {a.serve_args}; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"baseline (decode + encode), wall: {pct(base)}")
    for name, r in res.items():
        e = errors(r["X"], truth, after)
        budget = int(((r["flags"] >> FLAG_BITS["budget"]) & 1).sum())
        print(f"{name:7s} wall {pct(r['ns'])}; CPU {pct(r['cpu'])}; error {e[0]:.3f} cm / {e[1]:.3f} deg; "
              f"budget-flagged {budget}")
        slow = np.argsort(r["cpu"])[-5:][::-1]
        print("        slowest (CPU): " + ", ".join(f"t {log.t[k]:.3f} s {r['cpu'][k] / 1e3:.0f} us" for k in slow))
        print(f"        {r['counters']}")
    if "stream" in res and "window" in res:
        ws, ww = res["stream"], res["window"]
        for q in (50, 99):
            print(f"stream / window, CPU p{q}: {np.percentile(ws['cpu'], q) / np.percentile(ww['cpu'], q):.2f}x; "
                  f"wall p{q}: {np.percentile(ws['ns'], q) / np.percentile(ww['ns'], q):.2f}x")
        dp, dr = std_units(ww["X"], ww["C"], ws["X"])
        print(f"stream - window in the window's std: position max {dp.max():.3g} p99 {np.percentile(dp, 99):.3g} "
              f"mean {dp.mean():.3g}; rotation max {dr.max():.3g} p99 {np.percentile(dr, 99):.3g} mean {dr.mean():.3g}")
        big = np.flatnonzero(np.isfinite(ws["X"]).all(1))
        if big.size:
            d = std_units(ww["X"][big], ww["C"][big], ws["X"][big])[0]
            print(f"rows more than 0.5 std apart: {int((d > 0.5).sum())} of {big.size}")
    if offline is not None:
        Xo = offline[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
        e = errors(Xo, truth, after)
        print(f"offline estimate --mode window (fixed-lag smoothed, not causal): error {e[0]:.3f} cm / {e[1]:.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
