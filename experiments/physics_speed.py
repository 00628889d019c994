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

``--profile``: one smoother run with dynamics per sensor set (after a warm-up), timed by parts:
each Gauss-Newton solve (the plain start, the dynamics solves, gate re-solves: iterations, cost
evaluations, stop reason, seconds) and, summed over the run, the dynamics kernel with Jacobians
(linearization) and without (cost evaluations), the rest of the linearization (measurements,
motion prior), the rest of the cost evaluations, the banded solve (block Cholesky), and the
covariance::

    python experiments/physics_speed.py swing1k.parquet --profile --sensors li,sli

``--errors LOG [LOG ...]``: the smoother without and with dynamics on each whole LOG (simulated,
``gt_`` columns) per sensor set: mean / max position and rotation error of the rows with a pose,
iterations and seconds (the accuracy check of a change to the dynamics solve; 3 seeds at 100 Hz
and at 1 kHz with a 100 Hz AHRS)::

    python experiments/physics_speed.py --errors s1.parquet s2.parquet s3.parquet --sensors sl,li,sli

``--com-axes xyz``: the runs with dynamics estimate all three components of the centre-of-mass
offset (the behaviour before; default x and y), ``--fixed-com``: none (the file's centre of mass).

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


#: the smoother's options of the runs with dynamics (``--com-axes``: ``dynamics_com_axes``, the
#: centre-of-mass offset's components estimated; ``--fixed-com``: ``dynamics_com=False``)
DYNAMICS_OPTIONS: dict = {}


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
                r = smooth_trajectory(robot, t, Z, sensors=s, dynamics=k != "plain",
                                      **(DYNAMICS_OPTIONS if k != "plain" else {}))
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


class _Clock:
    """Seconds and calls of wrapped functions, by name (``--profile``)."""

    def __init__(self):
        self.s, self.n, self.patched = {}, {}, []

    def wrap(self, owner, attr: str, name: str) -> None:
        f = getattr(owner, attr)

        def timed(*args, **kw):
            t0 = time.perf_counter()
            try:
                return f(*args, **kw)
            finally:
                self.s[name] = self.s.get(name, 0.0) + time.perf_counter() - t0
                self.n[name] = self.n.get(name, 0) + 1

        setattr(owner, attr, timed)
        self.patched.append((owner, attr, f))

    def restore(self) -> None:
        for owner, attr, f in reversed(self.patched):
            setattr(owner, attr, f)
        self.patched = []


def profile(robot, t, Z, sets) -> None:
    """``--profile``: one run with dynamics per set, its time by parts (module docstring)."""
    import cablepose.smoothing.smoother as sm
    from cablepose.smoothing.chain import ChainProblem

    smooth_trajectory(robot, t[:100], Z[:100], sensors=sets[0], dynamics=True)  # compile
    for s in sets:
        w0 = time.perf_counter()
        smooth_trajectory(robot, t, Z, sensors=s)
        plain = time.perf_counter() - w0
        ck = _Clock()
        solves = []
        gn = sm.gauss_newton

        def logged(*args, gn=gn, ck=ck, solves=solves, **kw):
            c0 = dict(ck.n)
            w = time.perf_counter()
            out = gn(*args, **kw)
            rep = out[1]
            solves.append((kw.get("desc", ""), rep.iterations, ck.n.get("cost", 0) - c0.get("cost", 0),
                           rep.stop_reason, time.perf_counter() - w))
            return out

        sm.gauss_newton = logged
        ck.wrap(DynamicsTerms, "add_to_chain", "dynamics kernel, linearize")
        ck.wrap(DynamicsTerms, "cost", "dynamics kernel, cost")
        ck.wrap(ChainProblem, "linearize", "linearize")
        ck.wrap(ChainProblem, "cost", "cost")
        ck.wrap(ChainProblem, "solve", "banded solve")
        try:
            w0 = time.perf_counter()
            r = smooth_trajectory(robot, t, Z, sensors=s, dynamics=True, **DYNAMICS_OPTIONS)
            whole_s = time.perf_counter() - w0
        finally:
            sm.gauss_newton = gn
            ck.restore()
        print(f"{t.size} rows, sensors {s}: plain smoother {plain:.2f} s; with dynamics {whole_s:.2f} s "
              f"({whole_s / plain:.2f}x), {int(r.iterations[0])} iterations; timings "
              + ", ".join(f"{k} {v:.2f}" for k, v in r.timings.items()), flush=True)
        for desc, it, nc, why, sec in solves:
            print(f"    solve '{desc}': {it} iterations, {nc} cost evaluations, {sec:.2f} s ({why})", flush=True)
        lin_d, cost_d = ck.s.get("dynamics kernel, linearize", 0.0), ck.s.get("dynamics kernel, cost", 0.0)
        for name, sec in (("dynamics kernel, linearize", lin_d), ("rest of linearize", ck.s.get("linearize", 0) - lin_d),
                          ("dynamics kernel, cost", cost_d), ("rest of cost", ck.s.get("cost", 0) - cost_d),
                          ("banded solve", ck.s.get("banded solve", 0.0))):
            calls = ck.n.get(name, ck.n.get(name.replace("rest of ", ""), 0))
            print(f"    {name:28s} {sec:6.2f} s ({calls} calls)", flush=True)


def errors(robot, logs, sets) -> None:
    """``--errors``: mean / max errors without and with dynamics per log and set (module docstring)."""
    import pandas as pd

    from cablepose.evaluation import ape

    gt = [f"gt_{c}" for c in ("x", "y", "z", "roll", "pitch", "yaw")]
    for log in logs:
        lg = read_log(log, robot)
        X = pd.read_parquet(log, columns=gt).to_numpy()
        for s in sets:
            out, means = [], []
            for dyn in (False, True):
                w0 = time.perf_counter()
                r = smooth_trajectory(robot, lg.t, lg.measurements, sensors=s, dynamics=dyn,
                                      **(DYNAMICS_OPTIONS if dyn else {}))
                sec = time.perf_counter() - w0
                has = np.isfinite(r.xyz_rpy).all(axis=1)
                ep, eo = ape(r.xyz_rpy[has], X[has])
                out.append(f"{1e3 * ep.mean():.3f} / {np.rad2deg(eo.mean()):.3f} (max {1e3 * ep.max():.2f} / "
                           f"{np.rad2deg(eo.max()):.2f}) {int(r.iterations[0])} it {sec:.1f} s")
                means.append((ep.mean(), eo.mean()))
            gain = (means[0][0] / means[1][0], means[0][1] / means[1][1])
            print(f"{log} {s:3s} mm / deg: plain {out[0]}; dynamics {out[1]}; gain {gain[0]:.3f}x / {gain[1]:.3f}x",
                  flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="+", help="the log (several with --errors)")
    ap.add_argument("--first", type=int, default=1500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sensors", default="sl")
    ap.add_argument("--whole", action="store_true", help="time the whole smoother without / with dynamics")
    ap.add_argument("--errors", action="store_true", help="errors without / with dynamics on each whole LOG")
    ap.add_argument("--profile", action="store_true", help="one run with dynamics per set, timed by parts")
    ap.add_argument("--reference", action="store_true",
                    help="with --whole: also with the dynamics terms' numpy reference kernel (same run)")
    ap.add_argument("--com-axes", default=None,
                    help="the dynamics' centre-of-mass offset components estimated (default xy; xyz: before)")
    ap.add_argument("--fixed-com", action="store_true", help="the dynamics with the file's centre of mass, fixed")
    a = ap.parse_args(argv)
    if a.com_axes:
        DYNAMICS_OPTIONS["dynamics_com_axes"] = a.com_axes
    if a.fixed_com:
        DYNAMICS_OPTIONS["dynamics_com"] = False
    robot = load_robot()
    if a.errors:
        errors(robot, a.log, a.sensors.split(","))
        return
    lg = read_log(a.log[0], robot)
    if a.profile:
        profile(robot, lg.t[:a.first], lg.measurements[:a.first], a.sensors.split(","))
        return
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
