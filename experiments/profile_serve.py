"""In-process per-packet time of ``cablepose serve`` (issue 22): the work one packet costs the
server (decode, packet rules, estimator step, encode), without the socket.

A 1 kHz swing log (AHRS 100 Hz, 10 ms late) is encoded into measurement packets; after the
server's start-up warm-up every packet goes through ``Server.handle_packet`` once and its time is
taken with ``time.perf_counter_ns``. Same-run baselines: ``decode_request`` + ``encode_reply`` of
a fixed reply alone (the protocol's floor), and with ``--baseline-rev REV`` the same packets
through the package as committed at REV (e.g. ``main``), in a child process run just before.
``--stages`` times each stage of every packet (decode, packet rules, reading corrections, hold
bookkeeping and latency compensation, the compiled step, the rest of the compiled path, the
Python path, the reply with its prediction, encode; on the lean lane of the usual packet,
``StreamEstimator._lean_step``, its glue counts as "rules") and prints their percentiles and the 20
slowest packets stage by stage (the wrappers add about 1 us per stage). ``--profile`` adds a
cProfile table of the run.

    python experiments/profile_serve.py [--duration 5] [--serve-args="--hold-ms 11"] [--profile]
    python experiments/profile_serve.py --duration 10 --baseline-rev main --stages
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
STAGES = ("decode", "rules", "corrected", "readings", "kernel", "compiled_rest", "python_path", "reply", "encode")


def instrument(server):
    """Wrap the stages of one packet with timers (after the warm-up); returns the dict a packet's
    stage times (ns) accumulate in."""
    import cablepose.serve.server as srv

    cur = dict.fromkeys(STAGES, 0)
    clock = time.perf_counter_ns

    def wrap(name, fn):
        def timed(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                cur[name] += clock() - t0
        return timed

    est = server.est
    srv.decode_request = wrap("decode", srv.decode_request)
    srv.encode_reply = wrap("encode", srv.encode_reply)
    # the general step's stages, and the lean lane's (StreamEstimator._lean_step: its compiled packet start and held
    # attitude move count as readings, _lean_dk as the compiled path, the prediction as the reply; its glue as rules)
    for name, attr in (("corrected", "_corrected"), ("readings", "_readings"), ("compiled_rest", "_fast_dk"),
                       ("python_path", "_dk"), ("python_path", "_honest"), ("python_path", "_out"),
                       ("reply", "_reply"), ("readings", "_packet_in"), ("readings", "_move_held"),
                       ("compiled_rest", "_lean_dk"), ("reply", "_predict")):
        if hasattr(est, attr):
            setattr(est, attr, wrap(name, getattr(est, attr)))
    if getattr(est, "_kernel", None) is not None:
        est._kernel = (wrap("kernel", est._kernel[0]),) + tuple(est._kernel[1:])
    return cur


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
    p.add_argument("--stages", action="store_true", help="time every stage of every packet (see the docstring)")
    p.add_argument("--baseline-rev", default=None, help="also run the packets through the package at this git "
                   "revision (a child process, same log, same options) and print the ratios")
    p.add_argument("--json", default=None, help=argparse.SUPPRESS)  # the baseline child's figures
    a = p.parse_args(argv)
    if a.baseline_rev and not a.log:
        tmp_log = Path(tempfile.mkdtemp()) / "log.parquet"
        simulate(tmp_log, a.duration, a.errors, a.seed, a.trajectory)
        a.log = str(tmp_log)
    base_fig = None
    if a.baseline_rev:
        import json

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_common import revision_env

        out_json = Path(tempfile.mkdtemp()) / "base.json"
        cmd = [PY, __file__, "--log", a.log, "--serve-args", a.serve_args, "--gc", a.gc, "--trajectory",
               a.trajectory, "--json", str(out_json)]
        print(f"baseline: revision {a.baseline_rev} (child process)", flush=True)
        subprocess.run(cmd, check=True, env=revision_env(a.baseline_rev), stdout=subprocess.DEVNULL)
        base_fig = json.loads(out_json.read_text())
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
    cur = instrument(server) if a.stages else None
    stage_ns = np.zeros((N, len(STAGES)), dtype=np.int64)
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
        if cur is not None:
            for k in cur:
                cur[k] = 0
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        out = server.handle_packet(pk, time.perf_counter())
        ns[i] = time.perf_counter_ns() - t0
        cpu[i] = time.thread_time_ns() - c0
        if cur is not None:
            stage_ns[i] = [cur[k] for k in STAGES]
        statuses.append(decode_reply(out).status if out is not None else "dropped")
    if prof is not None:
        prof.disable()
    gc.callbacks.remove(on_gc)
    gc.enable()
    st, cnt = np.unique(statuses, return_counts=True)
    fig = {"wall_p50_us": np.percentile(ns, 50) / 1e3, "wall_p99_us": np.percentile(ns, 99) / 1e3,
           "wall_max_us": ns.max() / 1e3, "cpu_p50_us": np.percentile(cpu, 50) / 1e3,
           "cpu_p99_us": np.percentile(cpu, 99) / 1e3, "cpu_max_us": cpu.max() / 1e3,
           "base_cpu_p50_us": np.percentile(base_cpu, 50) / 1e3}
    if a.json:
        import json

        Path(a.json).write_text(json.dumps(fig))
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
    if base_fig is not None:
        print(f"baseline revision {a.baseline_rev}, same packets, same options (run just before):")
        for k in ("cpu_p50_us", "cpu_p99_us", "cpu_max_us", "wall_p50_us", "wall_p99_us", "wall_max_us"):
            print(f"  {k:12s} {base_fig[k]:8.1f} -> {fig[k]:8.1f}  ({base_fig[k] / fig[k]:.2f}x faster)")
        print(f"  protocol floor (decode + encode) CPU p50 {base_fig['base_cpu_p50_us']:.1f} -> "
              f"{fig['base_cpu_p50_us']:.1f} us (the load's yardstick)")
    if cur is not None:
        ki = STAGES.index("kernel")
        stage_ns[:, STAGES.index("compiled_rest")] -= stage_ns[:, ki]  # the kernel runs inside _fast_dk
        rules = ns - stage_ns.sum(axis=1)  # everything not inside a timed stage: the packet rules, glue
        stage_ns[:, STAGES.index("rules")] = np.maximum(rules, 0)
        print("stage times per packet (us; wrappers included): p50 / p99 / max")
        for j, name in enumerate(STAGES):
            col = stage_ns[:, j] / 1e3
            print(f"  {name:14s} {np.percentile(col, 50):7.1f} {np.percentile(col, 99):8.1f} {col.max():9.1f}")
        for what, key in (("wall", ns), ("CPU", cpu)):  # wall: preemption included; CPU: our own work
            print(f"the 20 slowest packets by {what} time (us): " + " ".join(f"{n[:8]:>8s}" for n in STAGES)
                  + "     wall      CPU status")
            for k in np.argsort(key)[-20:][::-1]:
                print(f"  #{k:<6d} " + " ".join(f"{v / 1e3:8.1f}" for v in stage_ns[k]) + f" {ns[k] / 1e3:8.1f} "
                      f"{cpu[k] / 1e3:8.1f} {statuses[k]}")
    if prof is not None:
        import pstats

        pstats.Stats(prof).sort_stats("tottime").print_stats(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
