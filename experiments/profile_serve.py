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

Every packet is also tagged with what it did (``--worst N``, default 50: the N slowest by wall and
by CPU time, and the tags of every packet slower than 1 ms): ``python`` (the Python path ran:
``gated`` a reading beyond the gate, ``reseed``, or another hand-back), ``gated`` (a reading
beyond the gate, on whichever path), ``refresh`` (the running variance factors were refreshed),
``gc<g>`` (a cyclic-GC collection of generation g inside it), ``ahrs`` (an attitude reading
arrived) or ``held``, ``general`` (the packet left the lean lane), ``logged`` (the server
wrote to stderr), ``compile`` (a numba
kernel got a new compiled version: counted after every packet slower than 1 ms) and
``after_budget`` (the packet before it was stopped by the time budget), ``preempted`` (its wall
time exceeds its CPU time by more than half: the machine's load, not our work), ``fault<n>`` (n
page faults of this thread inside it, minor + major, ``getrusage(RUSAGE_THREAD)``; read outside
the timed window). ``--mlock`` locks the process's memory first (``mlockall``, as ``serve
--realtime``), to compare the faults and their cost with and without. The memory blocks held after each packet minus before are summed over the run (the
timers' wrappers of ``--stages`` hold a few themselves).

    python experiments/profile_serve.py [--duration 5] [--serve-args="--hold-ms 11"] [--profile]
    python experiments/profile_serve.py --duration 10 --baseline-rev main --stages
    python experiments/profile_serve.py --duration 60 --baseline-rev main --stages --worst 50
    python experiments/profile_serve.py --duration 20 --lanes      # fused lane against the previous one, paired
    python experiments/profile_serve.py --duration 15 [--mlock]    # the page faults per packet (tag fault<n>)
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
    # attitude move count as readings, _lean_dk as the compiled path, the prediction as the reply; its glue as rules);
    # the fused lane's (_fused_step): its one compiled call (lean_packet) as the kernel, the rest of it as compiled_rest
    for name, attr in (("corrected", "_corrected"), ("readings", "_readings"), ("compiled_rest", "_fast_dk"),
                       ("python_path", "_dk"), ("python_path", "_honest"), ("python_path", "_out"),
                       ("reply", "_reply"), ("readings", "_packet_in"), ("readings", "_move_held"),
                       ("compiled_rest", "_lean_dk"), ("reply", "_predict"), ("compiled_rest", "_fused_step"),
                       ("kernel", "_lean_packet")):
        if hasattr(est, attr):
            setattr(est, attr, wrap(name, getattr(est, attr)))
    if getattr(est, "_kernel", None) is not None:
        est._kernel = (wrap("kernel", est._kernel[0]),) + tuple(est._kernel[1:])
    return cur


def compiled_versions() -> int:
    """The number of compiled versions of every numba kernel of the serve path (a new one: a compile)."""
    import numba

    n = 0
    for name in ("cablepose.solvers.kernels", "cablepose.solvers.leverage", "cablepose.solvers.serve_kernel",
                 "cablepose.smoothing.chain_kernels"):
        mod = sys.modules.get(name)
        if mod is None:
            continue
        for v in vars(mod).values():
            if isinstance(v, numba.core.registry.CPUDispatcher):
                n += len(v.signatures)
    return n


def packet_tags(server, est, z, reply_flags: list, stage: dict | None, before: dict, gcs: list, extra: list) -> list:
    """What one packet did (module docstring)."""
    tags = []
    fl = set(reply_flags)
    if stage is not None and stage.get("python_path", 0) > 0:
        tags.append("python")
    if fl & {"dropped", "suspect"} or before["gate"] != est.counts["gate"]:
        tags.append("gated")  # a reading beyond the gate (dropped, refused, or kept whole by the Python gate)
    if "reseeded" in fl:
        tags.append("reseed")
    rows = getattr(est, "e2_rows", 0)
    from cablepose.solvers.honest import MIN_ROWS

    if rows != before["e2"] and (rows % est.s.factor_every == 0 or rows == MIN_ROWS):
        tags.append("refresh")
    tags += [f"gc{g}" for g in gcs]
    n = est.robot.n_cables
    tags.append("ahrs" if np.isfinite(z[2 * n:]).all() else "held" if "held" in fl else "no_ahrs")
    if before["general"] != est.counts["general"]:
        tags.append("general")
    if before["errors"] != server.counters.internal_error:
        tags.append("logged")
    return tags + extra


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


def lanes(fused, previous, packets, a) -> int:
    """--lanes: the same packets through both servers alternately (module docstring)."""
    previous.est._lean_packet = None  # the lean lane as it was: packet_in, move_held_attitude, dk_step from Python
    previous.est.warm_up()  # its kernels (the fused lane's warm-up did not call them)
    if getattr(fused.est, "_lean_packet", None) is None:
        print("this revision has no fused lane (serve_kernel.lean_packet)")
        return 1
    gc.collect()
    gc.freeze()
    N = len(packets)
    cpu = {"fused": np.empty(N, dtype=np.int64), "previous": np.empty(N, dtype=np.int64)}
    wall = {"fused": np.empty(N, dtype=np.int64), "previous": np.empty(N, dtype=np.int64)}
    for i, pk in enumerate(packets):
        order = (("fused", fused), ("previous", previous)) if i % 2 else (("previous", previous), ("fused", fused))
        for name, srv in order:
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            srv.handle_packet(pk, time.perf_counter())
            wall[name][i] = time.perf_counter_ns() - t0
            cpu[name][i] = time.thread_time_ns() - c0
    skip = min(500, N // 10)  # the first packets: caches, the variance factors' warm-up
    print(f"{a.trajectory}, {N} packets at 1 kHz (AHRS 100 Hz, 10 ms late), serve {a.serve_args or '(defaults)'}; "
          f"each packet through both lanes, alternately; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} "
          f"cores (the replies' equality: tests/test_serve_kernel.py, with a budget no packet reaches)")
    print("per packet (handle_packet), us: previous lane -> fused lane (ratio)")
    for what, d in (("CPU", cpu), ("wall", wall)):
        for q in (50, 90, 99, 99.9):
            b, f = np.percentile(d["previous"][skip:], q) / 1e3, np.percentile(d["fused"][skip:], q) / 1e3
            print(f"  {what:4s} p{q:<5g} {b:8.1f} -> {f:8.1f}  ({b / f:.2f}x faster, {100 * (f / b - 1):+.0f}%)")
    return 0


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
    p.add_argument("--gc", choices=["on", "freeze", "off"], default="freeze",
                   help="cyclic GC during the timed loop: on, frozen (gc.freeze after the warm-up: serve's default) "
                   "or disabled")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--stages", action="store_true", help="time every stage of every packet (see the docstring)")
    p.add_argument("--worst", type=int, default=50, help="tag and list the N slowest packets (wall and CPU)")
    p.add_argument("--baseline-rev", default=None, help="also run the packets through the package at this git "
                   "revision (a child process, same log, same options) and print the ratios")
    p.add_argument("--lanes", action="store_true", help="pair the fused lane (one compiled call per usual packet, "
                   "serve_kernel.lean_packet) against the previous lean lane (its compiled pieces called one by one "
                   "from Python) in this process, packet by packet alternately (each packet through both, the order "
                   "swapped every packet): both see the same load")
    p.add_argument("--mlock", action="store_true", help="lock the process's memory (mlockall) before the timed "
                   "loop, as serve --realtime does")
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
               a.trajectory, "--json", str(out_json), "--worst", "0"]
        if a.stages:  # the same timers on both sides: they cost a few us per stage (a pairing without them on the
            cmd.append("--stages")  # baseline's side read as a 11-17% slower median)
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
    if a.lanes:
        return lanes(server, build(shlex.split(a.serve_args))[1], packets, a)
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

    in_packet: list = []  # the generations collected inside the current packet

    def on_gc(phase, info):
        if phase == "start":
            started["t"] = time.perf_counter()
        else:
            pauses.append((info["generation"], time.perf_counter() - started.get("t", time.perf_counter())))
            in_packet.append(info["generation"])

    gc.callbacks.append(on_gc)
    if a.mlock:
        from cablepose.serve.realtime import lock_memory

        why = lock_memory()
        print(f"--mlock: {why or 'memory locked'}", flush=True)
    import resource

    who = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)

    def faults() -> int:
        u = resource.getrusage(who)
        return u.ru_minflt + u.ru_majflt

    n_faults = np.zeros(N, dtype=np.int64)  # this thread's page faults inside each packet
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
    tags: list = []
    from cablepose.serve.protocol import decode_reply

    est = server.est
    est.counts = {"general": 0, "gate": 0}  # packets that left the lean lane (its None answer); Python gate steps
    import cablepose.serve.estimator as est_mod

    py_gate = est_mod.gate_removal

    def counted_gate(*args, **kw):
        est.counts["gate"] += 1
        return py_gate(*args, **kw)

    est_mod.gate_removal = counted_gate
    lean = getattr(est, "_lean_step", None)
    if lean is not None:
        def counted_lean(*args, **kw):
            r = lean(*args, **kw)
            if r is None:
                est.counts["general"] += 1
            return r
        est._lean_step = counted_lean
    versions = compiled_versions()
    getblocks = sys.getallocatedblocks
    alloc = np.zeros(N, dtype=np.int64)  # memory blocks held after each packet minus before
    for i, pk in enumerate(packets):
        if cur is not None:
            for k in cur:
                cur[k] = 0
        in_packet.clear()
        before = {"e2": getattr(est, "e2_rows", 0), "general": est.counts["general"], "gate": est.counts["gate"],
                  "errors": server.counters.internal_error}
        f0 = faults()
        b0 = getblocks()
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        out = server.handle_packet(pk, time.perf_counter())
        ns[i] = time.perf_counter_ns() - t0
        cpu[i] = time.thread_time_ns() - c0
        blocks = getblocks() - b0
        n_faults[i] = faults() - f0
        if cur is not None:
            stage_ns[i] = [cur[k] for k in STAGES]
        rep = decode_reply(out) if out is not None else None
        statuses.append(rep.status if rep is not None else "dropped")
        extra = ["after_budget"] if i and statuses[i - 1] == "budget_exceeded" else []
        if ns[i] > 1_000_000:
            v = compiled_versions()
            if v != versions:
                extra.append("compile")
                versions = v
        if ns[i] - cpu[i] > ns[i] / 2:
            extra.append("preempted")
        if n_faults[i]:
            extra.append(f"fault{int(n_faults[i])}")
        alloc[i] = blocks
        # one string per packet (not GC-tracked: a list per packet would itself trigger collections)
        tags.append(",".join(packet_tags(server, est, log.measurements[i], rep.flag_names() if rep is not None else [],
                                         dict(zip(STAGES, stage_ns[i])) if cur is not None else None, before,
                                         in_packet, extra)))
    if prof is not None:
        prof.disable()
    gc.callbacks.remove(on_gc)
    gc.enable()
    st, cnt = np.unique(statuses, return_counts=True)
    fig = {"wall_p50_us": np.percentile(ns, 50) / 1e3, "wall_p99_us": np.percentile(ns, 99) / 1e3,
           "wall_max_us": ns.max() / 1e3, "cpu_p50_us": np.percentile(cpu, 50) / 1e3,
           "cpu_p99_us": np.percentile(cpu, 99) / 1e3, "cpu_max_us": cpu.max() / 1e3,
           "base_cpu_p50_us": np.percentile(base_cpu, 50) / 1e3, "wall_over_1ms": int((ns > 1_000_000).sum()),
           "cpu_over_1ms": int((cpu > 1_000_000).sum())}
    if cur is not None:  # each stage's median (us), for the baseline's side-by-side table
        ki = STAGES.index("kernel")
        st_ns = stage_ns.copy()
        st_ns[:, STAGES.index("compiled_rest")] -= st_ns[:, ki]
        st_ns[:, STAGES.index("rules")] = np.maximum(ns - st_ns.sum(axis=1), 0)
        fig["stages_p50_us"] = {k: float(np.percentile(st_ns[:, j], 50)) / 1e3 for j, k in enumerate(STAGES)}
        fig["stages_mean_us"] = {k: float(st_ns[:, j].mean()) / 1e3 for j, k in enumerate(STAGES)}
    if a.json:
        import json

        Path(a.json).write_text(json.dumps(fig))
    print(f"{a.trajectory}, {N} packets at 1 kHz (AHRS 100 Hz, 10 ms late), serve {a.serve_args or '(defaults)'}, "
          f"gc {a.gc}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"per packet (handle_packet), wall: {percentiles(ns)}")
    print(f"per packet (handle_packet), CPU:  {percentiles(cpu)}")
    print(f"baseline (decode + encode only), wall: {percentiles(base)}")
    print(f"baseline (decode + encode only), CPU:  {percentiles(base_cpu)}")
    print(f"packets over 1 ms: wall {fig['wall_over_1ms']}, CPU {fig['cpu_over_1ms']} (of {N})")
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
    hit = n_faults > 0
    print(f"page faults inside the timed loop: {int(n_faults.sum())} in {int(hit.sum())} packets"
          + (f"; their CPU p50 / max {np.percentile(cpu[hit], 50) / 1e3:.1f} / {cpu[hit].max() / 1e3:.1f} us, "
             f"the others' {np.percentile(cpu[~hit], 50) / 1e3:.1f} / {cpu[~hit].max() / 1e3:.1f} us; packets over "
             f"1 ms CPU with a fault {int((hit & (cpu > 1_000_000)).sum())}, the 100 slowest by CPU with one "
             f"{int(hit[np.argsort(cpu)[-100:]].sum())}" if hit.any() else ""))
    fig["faults"] = int(n_faults.sum())
    if base_fig is not None:
        print(f"baseline revision {a.baseline_rev}, same packets, same options (run just before):")
        for k in ("cpu_p50_us", "cpu_p99_us", "cpu_max_us", "wall_p50_us", "wall_p99_us", "wall_max_us"):
            print(f"  {k:12s} {base_fig[k]:8.1f} -> {fig[k]:8.1f}  ({base_fig[k] / fig[k]:.2f}x faster)")
        for k in ("wall_over_1ms", "cpu_over_1ms"):
            if k in base_fig:
                print(f"  {k:12s} {base_fig[k]:8d} -> {fig[k]:8d}  (packets)")
        print(f"  protocol floor (decode + encode) CPU p50 {base_fig['base_cpu_p50_us']:.1f} -> "
              f"{fig['base_cpu_p50_us']:.1f} us (the load's yardstick)")
        if "stages_mean_us" in base_fig and "stages_mean_us" in fig:
            print("  stage, mean us per packet (p50): baseline -> now (both sides timed by the same wrappers)")
            for k in STAGES:
                print(f"    {k:14s} {base_fig['stages_mean_us'][k]:7.1f} ({base_fig['stages_p50_us'][k]:6.1f}) -> "
                      f"{fig['stages_mean_us'][k]:7.1f} ({fig['stages_p50_us'][k]:6.1f})")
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
    from collections import Counter

    for what, key in (("wall", ns), ("CPU", cpu)):
        slow = np.flatnonzero(key > 1_000_000)
        kinds = Counter(t.split("+")[0] for k in slow for t in set(tags[k].split(",")))
        print(f"packets over 1 ms by {what} time: {slow.size}; tags: "
              + (", ".join(f"{t} {c}" for t, c in kinds.most_common()) or "-"))
        print(f"the {a.worst} slowest packets by {what} time (us): wall, CPU, status, tags"
              + (", stage times" if cur is not None else ""))
        for k in np.argsort(key)[-a.worst:][::-1]:
            st = (" " + " ".join(f"{n}={v / 1e3:.0f}" for n, v in zip(STAGES, stage_ns[k]) if v >= 20_000)
                  if cur is not None else "")
            print(f"  #{k:<6d} {ns[k] / 1e3:8.1f} {cpu[k] / 1e3:8.1f} {statuses[k]:>18s} {tags[k]}{st}")
    print(f"memory blocks held after a packet minus before: total {int(alloc.sum())} over {N} packets "
          f"(first half {int(alloc[: N // 2].sum())}, second half {int(alloc[N // 2:].sum())}), "
          f"{int((alloc > 0).sum())} packets with more")
    if prof is not None:
        import pstats

        pstats.Stats(prof).sort_stats("tottime").print_stats(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
