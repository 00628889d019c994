"""Cost of the dynamics factor's linearization per smoother iteration (issue 21): the vectorized
blocks (``cablepose.smoothing.physics.DynamicsTerms.add_to_chain``) against the same terms as
Python-callback GTSAM factors through the user-factor mechanism
(``cablepose.smoothing.user_factors.UserFactors.add_to_chain``), and the plain smoother's whole
time on the same log for scale (same run; medians of ``--repeats``).

    python experiments/physics_speed.py LOG [--first ROWS] [--repeats 3]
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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--first", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sensors", default="sl")
    a = ap.parse_args(argv)
    robot = load_robot()
    lg = read_log(a.log, robot)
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
