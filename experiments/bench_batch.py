"""Batch DK speed against a same-run baseline (trust issue item 5 / performance issue item 3).

    python experiments/bench_batch.py            # 73,891 samples, sli, with covariance
    python experiments/bench_batch.py --defaults # full solve_batch with every default (+ honest std) vs DEFAULTS_BASELINE

The baseline is the batch solver as it was before the trust work (commit ``BASELINE``:
eigenvalues per iterate for the rank check, the hand-written ``spd_inverse`` for the
covariance), loaded from git (``git show BASELINE:src/cablepose/solvers/batch.py``) into its
own module and run on the same log, guesses and termination in the same process. Prints the
median of ``--repeats`` runs of the Gauss-Newton kernel alone (same starting guesses, single
thread and the default threads), the speed-up, the largest pose difference between the two,
and the time of the full ``solve_batch`` with the new defaults (plausibility, fault detection
and gate) against the kernel.
"""

from __future__ import annotations

import argparse
import time
import types

import numpy as np
from common import PAPER_N, paper_log, module_at

from cablepose.solvers import batch
from cablepose.solvers.termination import paper_setting, set_b

BASELINE = "affbdeb"  # main before the trust work
DEFAULTS_BASELINE = "4b6d7c1"  # main before the default path was made fast (issue 11)


def load_baseline(commit: str = BASELINE) -> types.ModuleType:
    """The batch.py module of ``commit`` (it imports today's models)."""
    return module_at(commit, "src/cablepose/solvers/batch.py", "baseline_batch")


#: the solver modules of the default ``solve_batch`` path, in import order
DEFAULT_PATH_MODULES = ("plausibility", "guess", "faults", "honest", "batch")


def load_default_path(commit: str) -> dict[str, types.ModuleType]:
    """The modules of :data:`DEFAULT_PATH_MODULES` as committed at ``commit`` (each with
    :func:`common.module_at`), wired to one another: while they load, ``cablepose.solvers.<name>``
    resolves to the loaded copy, so the old ``batch`` calls the old fault detectors,
    plausibility and guesses (models, ``dk`` and the kernels are today's). Returns name -> module."""
    import sys

    mods, saved = {}, {}
    try:
        for name in DEFAULT_PATH_MODULES:
            full = f"cablepose.solvers.{name}"
            mods[name] = module_at(commit, f"src/cablepose/solvers/{name}.py", f"baseline_{commit}_{name}")
            saved.setdefault(full, sys.modules.get(full))
            sys.modules[full] = mods[name]
    finally:
        for full, mod in saved.items():
            sys.modules[full] = mod
    return mods


_CPU: dict = {}  # id(fn) -> median process CPU time of the last _median_time(fn)


def _median_time(fn, repeats):
    times, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    _CPU[fn] = float(np.median(cpu))
    return float(np.median(times)), times, out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=PAPER_N)
    ap.add_argument("--sensors", default="sli")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--defaults", action="store_true",
                    help="time the full solve_batch with every default and honest_std against the same functions "
                         f"of {DEFAULTS_BASELINE} (loaded from git), same log and guesses, and compare their results")
    ap.add_argument("--errors", default="table3_gaussian", help="error configuration of the simulated log")
    args = ap.parse_args()
    robot, sim = paper_log(args.samples, errors=args.errors)
    if args.defaults:
        return bench_defaults(robot, sim, args)
    old = load_baseline()
    Z = batch.measurement_matrix_mask(robot, sim.measurements, args.sensors)
    N = len(Z)
    term = paper_setting("B-3sigma", robot)  # Algorithm 2 exactly (min_iterations 0): the same iterations
    G = batch.initial_guesses(robot, Z, term)
    print(f"batch DK kernel, {N} samples, sensors {args.sensors}, Algorithm 2 (3 sigma), with covariance; "
          f"median of {args.repeats}; baseline = batch.py of {BASELINE} loaded from git")
    blocks = [slice(a, min(N, a + batch._BLOCK)) for a in range(0, N, batch._BLOCK)]

    def run_old():
        return [old._solve_rows(robot, Z[b], term, G[b], True) for b in blocks]

    def run_new():
        return [batch._solve_rows(robot, Z[b], term, G[b], True) for b in blocks]

    def run_numpy():
        return [batch._solve_rows(robot, Z[b], term, G[b], True, kernel="numpy") for b in blocks]

    run_new()  # numba: compile (or load the cached machine code) outside the timing

    t_old, r_old, p_old = _median_time(run_old, args.repeats)
    t_new, r_new, p_new = _median_time(run_new, args.repeats)
    t_np, r_np, p_np = _median_time(run_numpy, args.repeats)
    X_old = np.concatenate([p.xyz_rpy for p in p_old])
    X_new = np.concatenate([p.xyz_rpy for p in p_new])
    C_old = np.concatenate([p.covariance for p in p_old])
    C_new = np.concatenate([p.covariance for p in p_new])
    both = np.isfinite(X_old).all(axis=1) & np.isfinite(X_new).all(axis=1)
    X_np = np.concatenate([p.xyz_rpy for p in p_np])
    st_np = np.concatenate([p.status for p in p_np])
    st_new = np.concatenate([p.status for p in p_new])
    print(f"  kernel {batch._resolve_kernel(None)} vs numpy kernel of today: numpy {1e6 * t_np / N:6.2f} us/pose "
          f"({t_old / t_np:.2f}x the baseline), compiled {t_np / t_new:.2f}x faster than numpy; statuses identical "
          f"{bool((st_np == st_new).all())}, max |pose difference| {np.nanmax(np.abs(X_np - X_new)):.2e}")
    print(f"  single thread: baseline {1e6 * t_old / N:6.2f} us/pose, new {1e6 * t_new / N:6.2f} us/pose, "
          f"speed-up {t_old / t_new:.2f}x  (runs: old {', '.join(f'{x:.2f}' for x in r_old)} s; "
          f"new {', '.join(f'{x:.2f}' for x in r_new)} s)")
    print(f"  single thread, process CPU time (less sensitive to a loaded machine): baseline "
          f"{1e6 * _CPU[run_old] / N:6.2f}, numpy kernel {1e6 * _CPU[run_numpy] / N:6.2f}, new "
          f"{1e6 * _CPU[run_new] / N:6.2f} us/pose; speed-up {_CPU[run_old] / _CPU[run_new]:.2f}x")
    print(f"  agreement: {both.sum()} of {N} rows solved by both, max |pose difference| "
          f"{np.abs(X_old[both] - X_new[both]).max():.2e}, max relative covariance difference "
          f"{(np.abs(C_old[both] - C_new[both]).max(axis=(1, 2)) / np.abs(C_old[both]).max(axis=(1, 2))).max():.2e}")
    t_oldt, _, _ = _median_time(lambda: old.solve_batch(robot, Z, term, G), args.repeats)
    t_newt, _, _ = _median_time(lambda: batch.solve_batch(robot, Z, term, G, faults=None, plausibility=None),
                                args.repeats)
    print(f"  default threads: baseline {1e6 * t_oldt / N:6.2f} us/pose, new {1e6 * t_newt / N:6.2f} us/pose, "
          f"speed-up {t_oldt / t_newt:.2f}x")
    t_def, _, d = _median_time(lambda: batch.solve_batch(robot, Z, set_b(robot, 3.0), G, t=sim.t), args.repeats)
    print(f"  new defaults (min_iterations 1, plausibility, fault detection + gate), same guesses: "
          f"{1e6 * t_def / N:6.2f} us/pose ({t_def / t_oldt:.2f}x the baseline's time); "
          f"rows with flags {int(sum(bool(f) for f in d.flags))}")


def bench_defaults(robot, sim, args):
    """``solve_batch`` with every default (range, frozen and slip detection, the residual gate,
    plausibility and re-seeding; set B 3 sigma, min_iterations 1) and then ``honest_std`` (the
    CLI's batch path), today's against :data:`DEFAULTS_BASELINE`'s modules, same guesses."""
    from cablepose.solvers import honest

    old = load_default_path(DEFAULTS_BASELINE)
    Z = batch.measurement_matrix_mask(robot, sim.measurements, args.sensors)
    N = len(Z)
    term = set_b(robot, 3.0)
    G = batch.initial_guesses(robot, Z, term)
    batch.solve_batch(robot, Z[:200], term, G[:200], t=sim.t[:200])  # numba: compile / load outside the timing
    honest.honest_std(robot, batch.solve_batch(robot, Z[:200], term, G[:200], t=sim.t[:200]), term)

    def run(b, h):
        def go():
            d = b.solve_batch(robot, Z, term, G, t=sim.t)
            t0 = time.perf_counter()
            out = h.honest_std(robot, d, term)
            go.honest.append(time.perf_counter() - t0)
            return d, out
        go.honest = []
        return go

    new_fn, old_fn = run(batch, honest), run(old["batch"], old["honest"])
    print(f"full solve_batch with defaults + honest_std, {N} samples, sensors {args.sensors}, {args.errors} errors, "
          f"median of {args.repeats}, interleaved; baseline = {DEFAULTS_BASELINE} from git")
    times = {"old": [], "new": []}
    hon = {"old": [], "new": []}
    for _ in range(args.repeats):
        for key, fn in (("old", old_fn), ("new", new_fn)):
            fn.honest.clear()
            t0 = time.perf_counter()
            res = fn()
            times[key].append(time.perf_counter() - t0)
            hon[key].append(fn.honest[0])
            if key == "old":
                r_old = res
            else:
                r_new = res
    med = {k: float(np.median(v)) for k, v in times.items()}
    mh = {k: float(np.median(v)) for k, v in hon.items()}
    for key in ("old", "new"):
        print(f"  {key:3s}: {1e6 * med[key] / N:6.2f} us/pose in all, solve_batch {1e6 * (med[key] - mh[key]) / N:6.2f}, "
              f"honest_std {1e6 * mh[key] / N:6.2f}  (runs {', '.join(f'{x:.2f}' for x in times[key])} s)")
    print(f"  speed-up {med['old'] / med['new']:.2f}x in all, solve_batch "
          f"{(med['old'] - mh['old']) / (med['new'] - mh['new']):.2f}x, honest_std {mh['old'] / mh['new']:.2f}x")
    (d_old, (h_old, f_old)), (d_new, (h_new, f_new)) = r_old, r_new
    same_st = all(a is b for a, b in zip(d_old.status, d_new.status)) and all(
        a is b for a, b in zip(h_old.status, h_new.status))
    same_fl = list(h_old.flags) == list(h_new.flags) and list(h_old.message) == list(h_new.message)
    both = np.isfinite(h_old.xyz_rpy)
    same_nan = bool(np.array_equal(both, np.isfinite(h_new.xyz_rpy)))
    dx = float(np.abs(h_old.xyz_rpy[both] - h_new.xyz_rpy[both]).max(initial=0.0))
    C0, C1 = h_old.covariance, h_new.covariance
    sc = np.abs(np.nan_to_num(C0)).max(axis=(1, 2)) + 1e-300
    dc = float(np.nanmax(np.abs(C0 - C1).max(axis=(1, 2)) / sc, initial=0.0))
    print(f"  results: statuses identical {same_st}, flags and messages identical {same_fl}, NaN poses identical "
          f"{same_nan}, max |pose difference| {dx:.1e}, max relative covariance difference {dc:.1e}, variance "
          f"factors {np.abs(f_old - f_new).max():.1e}; rows with flags {int(sum(bool(f) for f in h_new.flags))}")


if __name__ == "__main__":
    main()
