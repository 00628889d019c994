"""Cost of the dynamics factor's linearization per smoother iteration (issue 21): the vectorized
blocks (``cablepose.smoothing.physics.DynamicsTerms.add_to_chain``) against the same terms as
Python-callback GTSAM factors through the user-factor mechanism
(``cablepose.smoothing.user_factors.UserFactors.add_to_chain``), and the plain smoother's whole
time on the same log for scale (same run; medians of ``--repeats``).

    python experiments/physics_speed.py LOG [--first ROWS] [--repeats 3]

``--whole``: the whole smoother (``smooth_trajectory``, default options) without and with
``dynamics`` on the first ROWS of LOG, alternating, after a warm-up: median wall and CPU seconds
of ``--repeats`` runs each and their ratio (the target: with dynamics <= 2x), per sensor set::

    python experiments/physics_speed.py swing.parquet --whole --first 4901 --sensors sl,li,sli --repeats 3

``--reference``: also with the dynamics terms' numpy reference model (``DynamicsTerms(kernel="numpy")``,
the implementation before the compiled twin), its ratio and its largest difference from the compiled
one's trajectory.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cablepose.io.logs import read_log
from cablepose.models.robot import load_robot
from cablepose.smoothing.chain import ChainValues
from cablepose.smoothing.physics import DynamicsTerms
from cablepose.smoothing.smoother import smooth_trajectory
from cablepose.smoothing.user_factors import UserFactors


def _kernel(name: str) -> None:
    """The dynamics terms' kernel for the runs that follow ("numba": the compiled twin, the
    default; "numpy": the reference model functions)."""
    DynamicsTerms.__init__.__defaults__ = DynamicsTerms.__init__.__defaults__[:-1] + (name,)


def whole(robot, t, Z, sets, repeats: int, reference: bool = False) -> None:
    kinds = ["plain", "numba"] + (["numpy"] if reference else [])
    for k in kinds[1:]:
        _kernel(k)
        smooth_trajectory(robot, t[:100], Z[:100], sensors=sets[0], dynamics=True)  # compile
    for s in sets:
        times = {k: [] for k in kinds}
        errs = {}
        for _ in range(repeats):
            for k in kinds:
                _kernel("numba" if k == "plain" else k)
                w0, c0 = time.perf_counter(), time.process_time()
                r = smooth_trajectory(robot, t, Z, sensors=s, dynamics=k != "plain")
                times[k].append((time.perf_counter() - w0, time.process_time() - c0))
                errs[k] = (r.xyz_rpy, r.stop_reason, int(r.iterations[0]))
        _kernel("numba")
        (wa, ca), (wb, cb) = (np.median(np.array(times[k]), axis=0) for k in ("plain", "numba"))
        print(f"{t.size} rows, sensors {s}: smoother {wa:.2f} s wall / {ca:.2f} s CPU ({errs['plain'][2]} iterations), "
              f"with dynamics {wb:.2f} / {cb:.2f} s ({errs['numba'][2]} iterations): ratio {wb / wa:.2f}x wall, "
              f"{cb / ca:.2f}x CPU ({errs['numba'][1][:80]})", flush=True)
        if reference:
            wn, cn = np.median(np.array(times["numpy"]), axis=0)
            d = np.abs(errs["numpy"][0] - errs["numba"][0]).max(axis=0)
            print(f"    with dynamics, numpy reference kernel: {wn:.2f} / {cn:.2f} s: ratio {wn / wa:.2f}x wall, "
                  f"{cn / ca:.2f}x CPU; largest difference from the compiled one {1e3 * d[:3].max():.3g} mm / "
                  f"{np.rad2deg(d[3:]).max():.3g} deg", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--first", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sensors", default="sl")
    ap.add_argument("--whole", action="store_true", help="time the whole smoother without / with dynamics")
    ap.add_argument("--reference", action="store_true",
                    help="with --whole: also with the dynamics terms' numpy reference kernel (same run)")
    a = ap.parse_args(argv)
    robot = load_robot()
    lg = read_log(a.log, robot)
    if a.whole:
        whole(robot, lg.t[:a.first], lg.measurements[:a.first], a.sensors.split(","), a.repeats, a.reference)
        return
    t, Z = lg.t[:a.first], lg.measurements[:a.first]
    N = t.size
    plain = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        r = smooth_trajectory(robot, t, Z, sensors=a.sensors, marginals=True)
        plain.append(time.perf_counter() - t0)
    M = np.zeros((N, 4, 4))
    from cablepose.models.rotations import rotation_from_rpy

    M[:, :3, :3] = rotation_from_rpy(r.xyz_rpy[:, 3:])
    M[:, :3, 3] = r.xyz_rpy[:, :3]
    M[:, 3, 3] = 1.0
    values = ChainValues.from_matrices(M, r.twist)
    terms = DynamicsTerms(robot, t)
    user = UserFactors(terms.factors(), N, True)
    uv = user.values_from_chain(values)
    vec, cb = [], []
    for _ in range(a.repeats):
        D, U, g = np.zeros((N, 12, 12)), np.zeros((N - 1, 12, 12)), np.zeros((N, 12))
        t0 = time.perf_counter()
        terms.refresh()
        terms.add_to_chain(values, D, U, g)
        vec.append(time.perf_counter() - t0)
        D2, U2, g2 = np.zeros_like(D), np.zeros_like(U), np.zeros_like(g)
        t0 = time.perf_counter()
        user.add_to_chain(uv, D2, U2, g2)
        cb.append(time.perf_counter() - t0)
    p, v, c = (float(np.median(x)) for x in (plain, vec, cb))
    print(f"{N} rows, sensors {a.sensors}: plain smoother {p:.2f} s ({int(r.iterations[0])} iterations); "
          f"one dynamics linearization: vectorized {v:.3f} s, Python-callback factors {c:.3f} s "
          f"({c / v:.1f}x); per smoother iteration the callbacks alone are {c / (p / max(int(r.iterations[0]), 1)):.1f}x "
          f"the plain smoother's iteration")


if __name__ == "__main__":
    main()
