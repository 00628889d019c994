"""Benchmark of the WNOA noise level from the data (smoothing/psd.py) and of the sliding window.

1. q from the data, single q against change-point segments, on a quasi-static log, a swing log
   and a log that has both (rest, then a swing): the chosen q, the log-likelihood, and the
   accuracy of the linear WNOA smoother (``wnoa_linear_smooth``, an RTS smoother over the DK
   outputs) with each choice, against per-sample DK.
2. ``estimate_wnoa_psd`` CPU time on a 73,891-sample quasi-static log (median of repeats),
   beside a same-run baseline (one single-threaded batch DK pass over the same log).
3. The window at 100 Hz, default options, on the quasi-static and the swing logs, both engines
   in the same run (``engine="isam2"``, the reference, first: the ratios are against it, and
   ``engine="chain"``): CPU ms per sample offline (``run_window``) without and with marginals,
   and streaming (``SlidingWindow.add`` per sample plus its marginal: mean and p99); mean
   position / orientation errors against the truth and their ratios to batch DK.
4. Accuracy of both engines on the regimes of ``smoothing_regimes.py`` (quasi_static, driven,
   swing; sensor sets sli, li, sl; ``--regimes-s`` seconds each, default options).

    .venv/bin/python experiments/bench_window.py [--quick] [--cache DIR] [--skip psd,timing]

Logs are simulated once (``cablepose.sim.dynamics.simulate_regime``, ``realistic`` errors) and
cached in ``--cache``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cablepose.io.estimates import pose_errors
from cablepose.models.measurements import sensor_mask
from cablepose.models.robot import load_robot
from cablepose.sim.errors import load_errors
from cablepose.smoothing.psd import estimate_wnoa_psd, wnoa_linear_smooth, world_coordinates
from cablepose.smoothing.window import ENGINES, run_window
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.termination import paper_setting


def load_regime(robot, regime, duration_s, cache: Path, errors="realistic", seed=1, tag="", **options):
    f = cache / f"{regime}{tag}_{duration_s:g}s_{errors}_{seed}.npz"
    if f.exists():
        d = np.load(f)
        return d["t"], d["truth"], d["Z"]
    from cablepose.sim.dynamics import simulate_regime

    tic = time.perf_counter()
    sim = simulate_regime(robot, regime, duration_s, 100.0, load_errors(robot, errors), seed, progress=True, **options)
    print(f"  simulated {regime} {duration_s:g} s in {time.perf_counter() - tic:.0f} s")
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(f, t=sim.t, truth=sim.truth, Z=sim.measurements)
    return sim.t, sim.truth, sim.measurements


def mean_err(X, truth):
    pos, ang = pose_errors(X, truth)
    ok = np.isfinite(pos)
    return float(pos[ok].mean()), float(ang[ok].mean()), int((~ok).sum())


def psd_comparison(robot, logs):
    term = paper_setting("B-3sigma", robot)
    print("\n1) q from the data: single q against change-point segments (linear WNOA smoother over DK)")
    print(f"{'log':>18} {'option':>7} {'segs':>4} {'q_rot':>9} {'q_trans':>9} {'logL':>12} "
          f"{'DK pos mm':>9} {'lin pos mm':>10} {'ratio':>6} {'DK ang mrad':>11} {'lin ang':>8} {'ratio':>6}")
    for name, (t, truth, Z) in logs.items():
        dk = solve_batch(robot, Z, term)
        X = np.where(dk.ok[:, None], dk.xyz_rpy, np.nan)
        y, r = world_coordinates(X, dk.covariance)
        yt, _ = world_coordinates(truth, measurement_std=np.full(6, 1e-3))
        ok = np.isfinite(y).all(axis=1)
        # the unrolled rotation of the DK outputs and of the truth share their origin at the first row
        d_dk = np.abs(y - yt)
        for option in ("single", "auto"):
            est = estimate_wnoa_psd(t, X, dk.covariance, segments=option)
            sm = wnoa_linear_smooth(t, y, r, est.q_intervals(t))
            d_sm = np.abs(sm - yt)
            p_dk = np.linalg.norm(d_dk[ok, 3:], axis=1).mean() * 1e3
            p_sm = np.linalg.norm(d_sm[ok, 3:], axis=1).mean() * 1e3
            a_dk = np.linalg.norm(d_dk[ok, :3], axis=1).mean() * 1e3
            a_sm = np.linalg.norm(d_sm[ok, :3], axis=1).mean() * 1e3
            print(f"{name:>18} {option:>7} {len(est.segments):4d} {est.q_rot:9.3g} {est.q_trans:9.3g} "
                  f"{est.segmented_log_likelihood:12.1f} {p_dk:9.3f} {p_sm:10.3f} {p_sm / p_dk:6.2f} "
                  f"{a_dk:11.3f} {a_sm:8.3f} {a_sm / a_dk:6.2f}")
            if option == "auto" and len(est.segments) > 1:
                for line in est.describe().splitlines()[2:]:
                    print(f"{'':>18} {line}")


def psd_timing(robot, t, Z, repeats):
    """CPU time (time.process_time; single-threaded work) of estimate_wnoa_psd beside one
    single-threaded batch DK pass over the same log."""
    term = paper_setting("B-3sigma", robot)
    base, est_t = [], []
    for _ in range(repeats):
        tic = time.process_time()
        dk = solve_batch(robot, Z, term, workers=1)
        base.append(time.process_time() - tic)
        for option in ("single", "auto"):
            tic = time.process_time()
            est = estimate_wnoa_psd(t, dk.xyz_rpy, dk.covariance, segments=option)
            est_t.append((option, time.process_time() - tic))
    print(f"\n2) estimate_wnoa_psd on {t.size} samples (CPU s, median of {repeats})")
    b = float(np.median(base))
    print(f"   baseline batch DK, one thread (same run): {b:.3f} s")
    for option in ("single", "auto"):
        m = float(np.median([d for o, d in est_t if o == option]))
        print(f"   {option:>6}: {m:.3f} s ({m / b:.2f}x the batch DK)")
    print("   " + est.describe().replace("\n", "\n   "))


def streaming_times(robot, t, Z, lag_s, initial, engine):
    """CPU ms of each ``SlidingWindow.add`` call (one sample) followed by the marginal covariance
    of that sample's pose (the filtered std a streaming user reads)."""
    from cablepose.smoothing.window import SlidingWindow

    w = SlidingWindow(robot, lag_s, initial=initial, engine=engine)
    ms = np.empty(Z.shape[0])
    for i in range(Z.shape[0]):
        tic = time.process_time()
        up = w.add(t[i], Z[i])
        if up.key is not None:
            w.covariance(up.key)
        ms[i] = (time.process_time() - tic) * 1e3
    return ms, w.restarts


def window_figures(robot, logs, lag_s, engines=ENGINES):
    term = paper_setting("B-3sigma", robot)
    print(f"\n3) sliding window, lag {lag_s:g} s, default options (WNOA, q from the data, adapted online)")
    print("   CPU ms per sample (time.process_time). offline: run_window (blocks of 10, screening, fixed-lag "
          "output) without / with marginals; q given: with marginals and the final q given (no online re-estimation); stream: SlidingWindow.add per sample + that sample's marginal, mean "
          "and p99. ratio = engine / isam2 (same run); errors against the truth, ratio to batch DK")
    print(f"{'log':>18} {'engine':>6} {'N':>6} {'off ms':>7} {'off+marg':>8} {'ratio':>6} {'q given':>8} {'ratio':>6} "
          f"{'strm mean':>9} "
          f"{'p99':>6} {'ratio':>6} {'pos mm':>7} {'/DK':>5} {'ang mrad':>8} {'/DK':>5} {'restarts':>8}  statuses")
    for name, (t, truth, Z) in logs.items():
        dk = solve_batch(robot, Z, term)
        e_dk = mean_err(dk.xyz_rpy, truth)
        base = {}
        for engine in engines:
            tic = time.process_time()
            run_window(robot, t, Z, lag_s, initial=truth[0], covariance=False, engine=engine)
            w_ms = (time.process_time() - tic) / Z.shape[0] * 1e3
            tic = time.process_time()
            w1 = run_window(robot, t, Z, lag_s, initial=truth[0], covariance=True, engine=engine)
            wm_ms = (time.process_time() - tic) / Z.shape[0] * 1e3
            # the same with q given (w1's final q): the engine without the online q re-estimation
            tic = time.process_time()
            run_window(robot, t, Z, lag_s, initial=truth[0], covariance=True, engine=engine, prior=w1.prior)
            fq_ms = (time.process_time() - tic) / Z.shape[0] * 1e3
            st, restarts = streaming_times(robot, t, Z, lag_s, truth[0], engine)
            s_mean, s_p99 = float(st.mean()), float(np.percentile(st, 99))
            if not base:
                base = {"off": wm_ms, "strm": s_mean, "fq": fq_ms}
            e_w = mean_err(w1.xyz_rpy, truth)
            counts = {}
            for s_ in w1.status:
                counts[str(s_)] = counts.get(str(s_), 0) + 1
            print(f"{name:>18} {engine:>6} {Z.shape[0]:6d} {w_ms:7.3f} {wm_ms:8.3f} {wm_ms / base['off']:6.2f} "
                  f"{fq_ms:8.3f} {fq_ms / base['fq']:6.2f} "
                  f"{s_mean:9.3f} {s_p99:6.3f} {s_mean / base['strm']:6.2f} {e_w[0] * 1e3:7.3f} "
                  f"{e_w[0] / e_dk[0]:5.2f} {e_w[1] * 1e3:8.3f} {e_w[1] / e_dk[1]:5.2f} {restarts:8d}  {counts}")
            print(f"{'':>18} {w1.stop_reason}; {len(w1.psd)} q update(s), "
                  f"{sum(1 for h in w1.psd if h[2] == 'innovation alarm')} by innovation alarm")


def regime_accuracy(robot, duration_s, cache: Path, sensor_sets=("sli", "li", "sl"), engines=ENGINES):
    """Both engines on smoothing_regimes.py's regimes (quasi_static: the eq. 18 path; driven; swing),
    ``realistic`` errors, run_window defaults: mean position / orientation errors against the
    truth, their ratios chain / isam2 and to per-sample DK (batch DK), restarts, CPU ms per sample."""
    from collections import Counter

    from smoothing_regimes import quasi_static  # noqa: E402  (the same quasi-static log as that benchmark)

    term = paper_setting("B-3sigma", robot)
    errors = load_errors(robot, "realistic")
    print(f"\n4) accuracy on the regimes of smoothing_regimes.py ({duration_s:g} s, 100 Hz, realistic errors, "
          "run_window defaults, lag 1 s); ratio = engine / first engine")
    print(f"{'regime':>12} {'sens':>4} {'engine':>6} {'pos mm':>7} {'ratio':>6} {'/DK':>5} {'ang mdeg':>8} "
          f"{'ratio':>6} {'/DK':>5} {'ms/smp':>6} {'rst':>4}  statuses")
    for regime in ("quasi_static", "driven", "swing"):
        if regime == "quasi_static":
            f = cache / f"regime_quasi_static_{duration_s:g}s_realistic_1.npz"
            if not f.exists():
                sim = quasi_static(robot, duration_s, 100.0, errors, 1)
                cache.mkdir(parents=True, exist_ok=True)
                np.savez(f, t=sim.t, truth=sim.truth, Z=sim.measurements)
            d = np.load(f)
            t, truth, Z = d["t"], d["truth"], d["Z"]
        else:
            t, truth, Z = load_regime(robot, regime, duration_s, cache, tag="_regime")
        for sensors in sensor_sets:
            Zs = np.where(sensor_mask(robot, sensors)[None, :], Z, np.nan)
            dk = solve_batch(robot, Zs, term, sensors=sensors)
            e_dk = mean_err(dk.xyz_rpy, truth)
            first = None
            for engine in engines:
                tic = time.process_time()
                w = run_window(robot, t, Z, 1.0, sensors=sensors, engine=engine)
                ms = (time.process_time() - tic) / t.size * 1e3
                e = mean_err(w.xyz_rpy, truth)
                first = first or e
                counts = dict(Counter(str(s_) for s_ in w.status))
                rst = int(w.stop_reason.split(" restart")[0].rsplit(" ", 1)[-1])
                print(f"{regime:>12} {sensors:>4} {engine:>6} {e[0] * 1e3:7.3f} {e[0] / first[0]:6.3f} "
                      f"{e[0] / e_dk[0]:5.2f} {np.degrees(e[1]) * 1e3:8.2f} {e[1] / first[1]:6.3f} "
                      f"{e[1] / e_dk[1]:5.2f} {ms:6.3f} {rst:4d}  {counts}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short logs (development)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/cablepose_bench_window"))
    ap.add_argument("--lag", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: psd, timing, window, regimes")
    ap.add_argument("--engines", default="isam2,chain", help="window engines to time (the first is the baseline)")
    ap.add_argument("--regimes-s", type=float, default=20.0, help="seconds per regime in part 4 (accuracy)")
    args = ap.parse_args(argv)
    robot = load_robot()
    skip = set(filter(None, args.skip.split(",")))
    engines = tuple(args.engines.split(","))
    if "regimes" not in skip:
        regime_accuracy(robot, args.regimes_s, args.cache, engines=engines)
        skip.add("regimes")
    qs_s, sw_s = (20.0, 12.0) if args.quick else (60.0, 30.0)
    qs = load_regime(robot, "quasi_static", qs_s, args.cache)
    sw = load_regime(robot, "swing", sw_s, args.cache)
    t = sw[0]
    first_push = 0.15 * (t[-1] - t[0]) + t[0]  # the regime's big push
    swing_only = tuple(a[t >= first_push] for a in sw)
    # both characters: at rest for the first half, then pushed into a swing
    mixed = load_regime(robot, "swing", 2 * sw_s, args.cache, tag="_late",
                        pushes=((0.5, (20.0, 20.0, 8.0)), (0.75, (10.0, -12.0, 4.0))))
    logs = {"quasi-static": qs, "swing": swing_only, "rest, then swing": mixed}
    if "psd" not in skip:
        psd_comparison(robot, logs)
    if "timing" not in skip:
        big = load_regime(robot, "quasi_static", 738.9, args.cache)
        psd_timing(robot, big[0], big[2], 1 if args.quick else args.repeats)
    if "window" not in skip:
        window_figures(robot, logs, args.lag, engines)


if __name__ == "__main__":
    main()
