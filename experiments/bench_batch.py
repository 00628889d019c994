"""Batch DK speed against a same-run baseline (trust issue item 5 / performance issue item 3).

    python experiments/bench_batch.py            # 73,891 samples, sli, with covariance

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


def load_baseline(commit: str = BASELINE) -> types.ModuleType:
    """The batch.py module of ``commit`` (it imports today's models)."""
    return module_at(commit, "src/cablepose/solvers/batch.py", "baseline_batch")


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
    args = ap.parse_args()
    robot, sim = paper_log(args.samples)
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


if __name__ == "__main__":
    main()
