"""In-process per-packet time of ``cablepose serve --mode window`` (issue 22), stage by stage.

A 1 kHz swing log (AHRS 100 Hz, 10 ms late; as experiments/bench_serve.py) is encoded into
measurement packets; after the server's warm-up (and ``gc.freeze``, as serve does) every packet
goes through ``Server.handle_packet`` once, timed with ``time.perf_counter_ns`` (wall) and
``time.thread_time_ns`` (this thread's CPU: what the load cannot inflate by preemption), and
split into stages:

- ``server``: decode, the packet rules, encode (everything outside the estimator's step);
- ``readings``: the estimator's reading corrections, range test, holds and compensation;
- ``kernel``: the compiled window call (``window_step.stream_step``; at older revisions
  ``window_step.window_step``);
- ``window``: the Python of the window step around the compiled call (``_window_step`` minus
  the kernel: the window's bookkeeping, the q decisions, the estimator's history);
- ``reply``: the reply (and its prediction) before encoding; ``step``: the rest of the step.

Same-run baseline with ``--baseline-rev REV`` (e.g. ``main``): the same packets through the
package as committed at REV, in a child process run just before; the ratios are printed. The q
worker thread is not in the CPU column (its waits are in the wall column). ``--offline`` adds
``estimate --mode window --lag 0.2`` on the log (fixed-lag smoothed over the lag: not causal)
and the served poses' distance from it.

    python experiments/profile_window_stream.py [--duration 12] [--baseline-rev main] [--offline] [--serve-args="..."]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PY = sys.executable
STAGES = ("server", "readings", "kernel", "window", "reply", "step")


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


def instrument(est):
    """Timers around the estimator's stages and the compiled window call; returns the dict one
    packet's stage times (ns) accumulate in."""
    import cablepose.smoothing.window_step as ws

    cur = dict.fromkeys(("step", "corrected", "readings", "window_step", "kernel", "reply"), 0)
    clock = time.perf_counter_ns

    def wrap(name, fn):
        def timed(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                cur[name] += clock() - t0
        return timed

    for name, attr in (("step", "step"), ("corrected", "_corrected"), ("readings", "_readings"),
                       ("window_step", "_window_step"), ("reply", "_reply")):
        setattr(est, attr, wrap(name, getattr(est, attr)))
    # the compiled call the window module makes per packet (a module attribute, looked up per call)
    kern = "stream_step" if hasattr(ws, "stream_step") else "window_step"
    setattr(ws, kern, wrap("kernel", getattr(ws, kern)))
    return cur


def measure(log_path: str, serve_args: list[str]) -> dict:
    from cablepose.io.logs import read_log
    from cablepose.serve.protocol import decode_reply, encode_request

    robot, est, server = build(serve_args)
    log = read_log(log_path, robot)
    packets = [encode_request(i + 1, float(t), z) for i, (t, z) in enumerate(zip(log.t, log.measurements))]
    N = len(packets)
    cur = instrument(est)
    st = np.zeros((N, len(STAGES)), dtype=np.int64)
    ns = np.empty(N, dtype=np.int64)
    cpu = np.empty(N, dtype=np.int64)
    X = np.full((N, 6), np.nan)
    gc.collect()
    gc.freeze()
    clock = time.perf_counter_ns
    for i, pk in enumerate(packets):
        for k in cur:
            cur[k] = 0
        c0 = time.thread_time_ns()
        t0 = clock()
        out = server.handle_packet(pk, time.perf_counter())
        ns[i] = clock() - t0
        cpu[i] = time.thread_time_ns() - c0
        c = cur
        st[i] = (ns[i] - c["step"], c["corrected"] + c["readings"], c["kernel"], c["window_step"] - c["kernel"],
                 c["reply"], c["step"] - c["corrected"] - c["readings"] - c["window_step"] - c["reply"])
        if out is not None:
            X[i] = decode_reply(out).xyz_rpy
    gc.unfreeze()
    w = est.window
    waits = (getattr(w, "psd_waits", None), getattr(w, "psd_late", None))
    hist = [(float(h[0]), h[2]) for h in getattr(w, "psd_history", [])]
    if hasattr(w, "close"):
        w.close()
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

    after = log.t >= log.t[0] + 1.0
    ok = after & np.isfinite(X).all(axis=1)
    gt = log.ground_truth
    pos = 100 * np.linalg.norm(X[ok, :3] - gt[ok, :3], axis=1).mean()
    ori = np.rad2deg(rotation_angle_between(rotation_from_rpy(X[ok, 3:]), rotation_from_rpy(gt[ok, 3:]))).mean()
    slow = np.argsort(ns)[-10:][::-1]
    return {"N": N, "ns": ns.tolist(), "cpu": cpu.tolist(), "stages": st.tolist(), "X": X.tolist(),
            "pos_cm": float(pos), "ori_deg": float(ori), "waits": waits, "psd_history": hist,
            "counters": server.counters.line(), "t": log.t.tolist(), "slow": slow.tolist()}


def pct(a) -> str:
    a = np.asarray(a) / 1e3
    return f"{np.percentile(a, 50):7.1f} {np.percentile(a, 99):8.1f} {a.max():9.1f}"


def report(name: str, fig: dict) -> None:
    ns, cpu, st = np.array(fig["ns"]), np.array(fig["cpu"]), np.array(fig["stages"])
    print(f"{name}: {fig['N']} packets; error {fig['pos_cm']:.3f} cm / {fig['ori_deg']:.3f} deg; q updates "
          f"{fig['psd_history']}, waited for, applied late {fig['waits']}")
    print(f"  {'us':14s} {'p50':>7s} {'p99':>8s} {'max':>9s}")
    print(f"  {'wall':14s} {pct(ns)}")
    print(f"  {'CPU':14s} {pct(cpu)}")
    for j, s in enumerate(STAGES):
        print(f"  {s:14s} {pct(st[:, j])}")
    t = np.array(fig["t"])
    print("  slowest (wall): " + ", ".join(f"t {t[k]:.3f} s {ns[k] / 1e3:.0f} us (CPU {cpu[k] / 1e3:.0f})"
                                           for k in fig["slow"][:6]))
    print(f"  {fig['counters']}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=12.0)
    p.add_argument("--errors", default="table3_gaussian")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", default=None, help="use this 1 kHz log instead of simulating one")
    p.add_argument("--serve-args", default="", help="more options of 'cablepose serve' (after --mode window --lag 0.2)")
    p.add_argument("--baseline-rev", default=None, help="also run the packets through the package at this git "
                   "revision (a child process, run first) and print the ratios")
    p.add_argument("--offline", action="store_true", help="also estimate --mode window on the log")
    p.add_argument("--json", default=None, help=argparse.SUPPRESS)  # the baseline child's figures
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp())
    if not a.log:
        a.log = str(tmp / "swing1k.parquet")
        simulate(Path(a.log), a.duration, a.errors, a.seed)
    args = ["--mode", "window", "--lag", "0.2", *shlex.split(a.serve_args)]
    if a.json:
        Path(a.json).write_text(json.dumps(measure(a.log, args)))
        return 0
    base = None
    if a.baseline_rev:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_common import revision_env

        out = tmp / "base.json"
        print(f"baseline: revision {a.baseline_rev} (child process, first)", flush=True)
        subprocess.run([PY, __file__, "--log", a.log, "--serve-args", a.serve_args, "--json", str(out)], check=True,
                       env=revision_env(a.baseline_rev))
        base = json.loads(out.read_text())
    fig = measure(a.log, args)
    print(f"swing at 1 kHz (AHRS 100 Hz, 10 ms late), serve {' '.join(args)}; load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores")
    if base is not None:
        report(f"baseline {a.baseline_rev}", base)
    report("this tree", fig)
    if base is not None:
        for what in ("ns", "cpu"):
            b, f = np.array(base[what]), np.array(fig[what])
            print(f"{'wall' if what == 'ns' else 'CPU'} ratio baseline / this tree: p50 "
                  f"{np.percentile(b, 50) / np.percentile(f, 50):.2f}x, p99 {np.percentile(b, 99) / np.percentile(f, 99):.2f}x, "
                  f"max {b.max() / f.max():.2f}x")
        Xb, Xf = np.array(base["X"]), np.array(fig["X"])
        ok = np.isfinite(Xb).all(axis=1) & np.isfinite(Xf).all(axis=1)
        d = np.abs(Xb[ok] - Xf[ok])
        print(f"poses, this tree - baseline: position max {100 * d[:, :3].max():.4f} cm, angles max "
              f"{np.rad2deg(d[:, 3:]).max():.4f} deg")
    if a.offline:
        import cablepose
        from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

        off = cablepose.estimate(a.log, mode="window", lag=0.2)
        Xo = off[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
        Xf = np.array(fig["X"])
        t = np.array(fig["t"])
        from cablepose.io.logs import read_log
        from cablepose.models.robot import load_robot

        gt = read_log(a.log, load_robot()).ground_truth
        ok = (t >= t[0] + 1.0) & np.isfinite(Xo).all(axis=1) & np.isfinite(Xf).all(axis=1)
        eo = 100 * np.linalg.norm(Xo[ok, :3] - gt[ok, :3], axis=1).mean()
        ro = np.rad2deg(rotation_angle_between(rotation_from_rpy(Xo[ok, 3:]), rotation_from_rpy(gt[ok, 3:]))).mean()
        dp = 100 * np.linalg.norm(Xf[ok, :3] - Xo[ok, :3], axis=1)
        dr = np.rad2deg(rotation_angle_between(rotation_from_rpy(Xf[ok, 3:]), rotation_from_rpy(Xo[ok, 3:])))
        print(f"offline estimate --mode window (smoothed over the lag, not causal): error {eo:.3f} cm / {ro:.3f} deg; "
              f"served - offline: position mean {dp.mean():.3f} / max {dp.max():.3f} cm, rotation mean "
              f"{dr.mean():.3f} / max {dr.max():.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
