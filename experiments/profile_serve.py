"""In-process per-packet time of ``cablepose serve`` (issue 22): the work one packet costs the
server (decode, packet rules, estimator step, encode), without the socket.

A 1 kHz swing log (AHRS 100 Hz, 10 ms late) is encoded into measurement packets; after the
server's start-up warm-up every packet goes through ``Server.handle_packet`` once and its time is
taken with ``time.perf_counter_ns``. Same-run baseline: ``decode_request`` + ``encode_reply`` of
a fixed reply alone (the protocol's floor). ``--profile`` adds a cProfile table of the run.

    python experiments/profile_serve.py [--duration 5] [--serve-args="--hold-ms 11"] [--profile]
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


def simulate(path: Path, duration: float, errors: str, seed: int, trajectory: str) -> None:
    subprocess.run([PY, "-m", "cablepose", "simulate", "--trajectory", trajectory, "--rate", "1000", "--ahrs-rate",
                    "100", "--ahrs-latency-ms", "10", "--duration", str(duration), "--errors", errors, "--seed",
                    str(seed), "--out", str(path), "--quiet"], check=True)


def build(serve_args: list[str]):
    from cablepose.cli import build_parser
    from cablepose.cli.serve import _warm_up, serve_settings
    from cablepose.models.robot import load_robot
    from cablepose.serve.estimator import StreamEstimator
    from cablepose.serve.server import Server

    args = build_parser("serve").parse_args(["serve", *serve_args])
    robot = load_robot(args.robot)
    est = StreamEstimator(robot, serve_settings(args, robot))
    _warm_up(est, robot)
    return robot, Server(est, late_s=args.late_ms / 1000.0)


def percentiles(ns: np.ndarray) -> str:
    us = ns / 1e3
    return (f"p50 {np.percentile(us, 50):.1f} us, p99 {np.percentile(us, 99):.1f} us, "
            f"max {us.max():.1f} us, mean {us.mean():.1f} us")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--trajectory", default="swing")
    p.add_argument("--errors", default="table3_gaussian")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", default=None)
    p.add_argument("--serve-args", default="", help="options of 'cablepose serve', e.g. \"--hold-ms 11\"")
    p.add_argument("--gc", choices=["on", "freeze", "off"], default="on",
                   help="cyclic GC during the timed loop: on, frozen (gc.freeze after the warm-up) or disabled")
    p.add_argument("--profile", action="store_true")
    a = p.parse_args(argv)
    from cablepose.io.logs import read_log
    from cablepose.serve.protocol import decode_request, encode_reply, encode_request

    with tempfile.TemporaryDirectory() as tmp:
        log_path = Path(a.log) if a.log else Path(tmp) / "log.parquet"
        if not a.log:
            simulate(log_path, a.duration, a.errors, a.seed, a.trajectory)
        robot, server = build(shlex.split(a.serve_args))
        log = read_log(log_path, robot)
    packets = [encode_request(i + 1, float(t), z) for i, (t, z) in enumerate(zip(log.t, log.measurements))]
    N = len(packets)
    # baseline: the protocol alone
    r0 = server._no_pose(0, "superseded", 0.0, time.perf_counter())
    base = np.empty(N, dtype=np.int64)
    base_cpu = np.empty(N, dtype=np.int64)
    for i, pk in enumerate(packets):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        decode_request(pk)
        encode_reply(r0)
        base[i] = time.perf_counter_ns() - t0
        base_cpu[i] = time.thread_time_ns() - c0
    if a.gc == "freeze":
        gc.collect()
        gc.freeze()
    elif a.gc == "off":
        gc.collect()
        gc.disable()
    pauses = []  # (generation, seconds) of every cyclic-GC collection inside the timed loop
    started = {}

    def on_gc(phase, info):
        if phase == "start":
            started["t"] = time.perf_counter()
        else:
            pauses.append((info["generation"], time.perf_counter() - started.get("t", time.perf_counter())))

    gc.callbacks.append(on_gc)
    prof = None
    if a.profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    ns = np.empty(N, dtype=np.int64)
    cpu = np.empty(N, dtype=np.int64)  # this thread's CPU time: what the load cannot inflate (preemption)
    statuses = []
    from cablepose.serve.protocol import decode_reply

    for i, pk in enumerate(packets):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        out = server.handle_packet(pk, time.perf_counter())
        ns[i] = time.perf_counter_ns() - t0
        cpu[i] = time.thread_time_ns() - c0
        statuses.append(decode_reply(out).status if out is not None else "dropped")
    if prof is not None:
        prof.disable()
    gc.callbacks.remove(on_gc)
    gc.enable()
    st, cnt = np.unique(statuses, return_counts=True)
    print(f"{a.trajectory}, {N} packets at 1 kHz (AHRS 100 Hz, 10 ms late), serve {a.serve_args or '(defaults)'}, "
          f"gc {a.gc}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"per packet (handle_packet), wall: {percentiles(ns)}")
    print(f"per packet (handle_packet), CPU:  {percentiles(cpu)}")
    print(f"baseline (decode + encode only), wall: {percentiles(base)}")
    print(f"baseline (decode + encode only), CPU:  {percentiles(base_cpu)}")
    print(f"CPU ratio p50 {np.percentile(cpu, 50) / np.percentile(base_cpu, 50):.1f}x")
    print(f"wall ratio p50 {np.percentile(ns, 50) / np.percentile(base, 50):.1f}x, p99 "
          f"{np.percentile(ns, 99) / np.percentile(base, 99):.1f}x")
    slow = np.argsort(ns)[-5:][::-1]
    print("slowest packets:", ", ".join(f"#{k} {ns[k] / 1e3:.0f} us ({statuses[k]})" for k in slow))
    print("statuses:", ", ".join(f"{s} {c}" for s, c in zip(st, cnt)))
    print(server.counters.line())
    for g in range(3):
        d = [s for gen, s in pauses if gen == g]
        if d:
            print(f"cyclic GC generation {g}: {len(d)} collections, longest {1e6 * max(d):.0f} us, "
                  f"total {1e3 * sum(d):.1f} ms")
    if not pauses:
        print("cyclic GC: no collection inside the timed loop")
    if prof is not None:
        import pstats

        pstats.Stats(prof).sort_stats("tottime").print_stats(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
