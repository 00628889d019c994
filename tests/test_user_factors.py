"""A user's own GTSAM factors in the smoother and the window: the compiled engines fold GTSAM's
linearization of the factor into their chain system and give the answer of GTSAM's own
optimizer on the same graph (poses to 1e-9); factors the chain cannot take make the mode fall
back to GTSAM and say so; bad keys are refused with a message naming the factor."""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np
import pytest

from cablepose.errors import OptionError
from cablepose.models.robot import load_robot
from cablepose.models.rotations import pose_from_xyz_rpy
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.smoothing.graph import reference_graph
from cablepose.smoothing.motion import MotionPrior, initial_twists, motion_factors, pose_key, twist_key
from cablepose.smoothing.smoother import WEAK_PRIOR_SIGMA, smooth_trajectory
from cablepose.smoothing.window import STIFF_LIMIT, run_window

pytest.importorskip("numba")

N = 120
#: q large enough that GTSAM's own WnoaMotionFactorPose3 keeps its full covariance (q dt^2 / 2 > 1e-9
#: at 100 Hz), so GTSAM's optimizer solves exactly the graph the engines solve
PRIOR = MotionPrior(psd_rot=1e-2, psd_trans=1e-3)
TIGHT = dict(rel_tol=0.0, step_tol=1e-13, max_iterations=60, gate_probability=None, motion_gate=False)


@pytest.fixture(scope="module")
def sim():
    robot = load_robot()
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[:N], full.controlled[:N], full.description)
    return robot, simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=11)


def probe_error(point_m, this: gtsam.CustomFactor, values: gtsam.Values, H):
    """A touch probe: the platform origin is at ``point_m`` (world, m)."""
    T = values.atPose3(this.keys()[0])
    R = T.rotation().matrix()
    if H is not None:
        H[0] = np.hstack([np.zeros((3, 3)), R])  # d p / d [omega, v] through Pose3.retract
    return T.translation() - point_m


def probe_factors(truth, rows, sigma_m=2e-4, offset_m=(0.0, 0.0, 0.0)):
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_m)
    return [gtsam.CustomFactor(noise, [pose_key(int(k))], partial(probe_error, truth[k, :3] + np.asarray(offset_m)))
            for k in rows]


def _gtsam_optimum(graph: gtsam.NonlinearFactorGraph, start: gtsam.Values) -> gtsam.Values:
    params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(30)
    return gtsam.GaussNewtonOptimizer(graph, start, params).optimize()


def _poses(values: gtsam.Values, n: int) -> np.ndarray:
    out = np.empty((n, 6))
    for k in range(n):
        T = values.atPose3(pose_key(k))
        out[k] = np.concatenate([T.translation(), T.rotation().rpy()])
    return out


def _start(truth, t):
    M = np.array([pose_from_xyz_rpy(x).matrix() for x in truth])
    V = initial_twists(M, t)
    v = gtsam.Values()
    for k in range(len(truth)):
        v.insert(pose_key(k), gtsam.Pose3(M[k]))
        v.insert(twist_key(k), V[k])
    return v


def _smoother_graph(robot, t, Z, X0, extra) -> gtsam.NonlinearFactorGraph:
    """The smoother's graph written with GTSAM's own factors: one CustomFactor per reading,
    GTSAM's WNOA factors, the weak priors on the first pose and twist, the user's factors."""
    g = reference_graph(robot, Z, pose_key(np.arange(len(Z))))
    g.push_back(motion_factors(t, PRIOR))
    g.add(gtsam.PriorFactorPose3(pose_key(0), pose_from_xyz_rpy(X0[0]), gtsam.noiseModel.Isotropic.Sigma(6, WEAK_PRIOR_SIGMA)))
    g.add(gtsam.PriorFactorVector(twist_key(0), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, WEAK_PRIOR_SIGMA)))
    for f in extra:
        g.add(f)
    return g


def _same_pose(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    d = a - b
    d[:, 3:] = (d[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(d).max() < tol, np.abs(d).max()


def test_user_pose_factor_moves_the_smoother_as_gtsams_optimizer_does(sim):
    """A probe factor on 3 poses, 1 cm off the truth (a biased probe): the compiled smoother, the
    GTSAM-engine smoother and GTSAM's GaussNewtonOptimizer on the same graph agree to 1e-9,
    and the factor moves the answer by millimetres."""
    robot, s = sim
    rows = [20, 60, 100]
    X0 = s.truth.copy()
    base = smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, initial=X0, **TIGHT)
    assert all(str(x) == "smoothed" for x in base.status) and not any(base.flags)
    res = {}
    for impl in ("vectorized", "gtsam"):
        extra = probe_factors(s.truth, rows, offset_m=(0.01, 0.0, 0.0))
        res[impl] = smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, initial=X0, implementation=impl,
                                      extra_factors=extra, **TIGHT)
        assert "converged" in res[impl].stop_reason
    assert res["vectorized"].engine.startswith("compiled + 3 user factor(s)")
    assert res["gtsam"].engine.startswith("gtsam + 3 user factor(s)")
    extra = probe_factors(s.truth, rows, offset_m=(0.01, 0.0, 0.0))
    opt = _poses(_gtsam_optimum(_smoother_graph(robot, s.t, s.measurements, X0, extra), _start(s.truth, s.t)), N)
    _same_pose(res["vectorized"].xyz_rpy, opt, 1e-9)
    _same_pose(res["gtsam"].xyz_rpy, opt, 1e-9)
    moved = np.abs(res["vectorized"].xyz_rpy[rows, 0] - base.xyz_rpy[rows, 0])
    assert moved.min() > 1e-3, moved  # the probe pulls its rows by millimetres


def test_factors_on_twists_and_consecutive_poses_go_into_the_chain(sim):
    robot, s = sim
    X0 = s.truth.copy()
    extra = [gtsam.PriorFactorVector(twist_key(40), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)),
             gtsam.BetweenFactorPose3(pose_key(70), pose_key(71), gtsam.Pose3(),
                                      gtsam.noiseModel.Isotropic.Sigma(6, 1e-5))]
    a = smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, initial=X0, extra_factors=extra, **TIGHT)
    b = smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, initial=X0, extra_factors=extra,
                          implementation="gtsam", **TIGHT)
    assert a.engine.startswith("compiled") and "GTSAM elimination" not in a.stop_reason
    _same_pose(a.xyz_rpy, b.xyz_rpy, 1e-9)
    np.testing.assert_allclose(a.twist, b.twist, rtol=0, atol=1e-8)
    assert np.abs(a.twist[40]).max() < 0.05 * np.abs(b.twist[30]).max() + 1e-3  # the twist prior holds


def test_a_factor_between_distant_samples_falls_back_to_gtsam_and_says_so(sim):
    """A loop closure (the platform back at the same pose 80 samples later) cannot go into the
    block-tridiagonal system: the smoother runs on GTSAM's elimination and equals GTSAM's
    optimizer on the same graph."""
    robot, s = sim
    X0 = s.truth.copy()
    Tij = pose_from_xyz_rpy(s.truth[10]).between(pose_from_xyz_rpy(s.truth[90]))
    extra = [gtsam.BetweenFactorPose3(pose_key(10), pose_key(90), Tij, gtsam.noiseModel.Isotropic.Sigma(6, 1e-4))]
    r = smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, initial=X0, extra_factors=extra, marginals=True,
                          **TIGHT)
    assert r.engine.startswith("gtsam") and "engine: GTSAM elimination" in r.stop_reason
    assert np.isfinite(r.covariance).all()
    opt = _poses(_gtsam_optimum(_smoother_graph(robot, s.t, s.measurements, X0, extra), _start(s.truth, s.t)), N)
    _same_pose(r.xyz_rpy, opt, 1e-9)


def _window_graph(robot, t, Z, extra, lag_init) -> gtsam.NonlinearFactorGraph:
    """The window's graph (lag longer than the log) with GTSAM's own factors: the anchor prior
    at the first sample's DK solution, the first twist's prior, WNOA factors with the window's
    floor on q, one CustomFactor per reading, the user's factors."""
    from cablepose.solvers.dk import solve_sample
    from cablepose.solvers.termination import paper_setting

    first = solve_sample(robot, Z[0], lag_init, paper_setting("B-3sigma", robot), covariance=False).world_T_platform
    g = reference_graph(robot, Z, pose_key(np.arange(len(Z))))
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        q = np.maximum(PRIOR.q, STIFF_LIMIT / dt**3)
        g.add(gtsam.WnoaMotionFactorPose3(gtsam.StateData(pose_key(k), twist_key(k), float(t[k])),
                                          gtsam.StateData(pose_key(k + 1), twist_key(k + 1), float(t[k] + dt)), q))
    g.add(gtsam.PriorFactorPose3(pose_key(0), first, gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    g.add(gtsam.PriorFactorVector(twist_key(0), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, 10.0)))
    for f in extra:
        g.add(f)
    return g


def test_user_pose_factor_moves_the_window_as_gtsams_optimizer_does(sim):
    """The compiled window (lag longer than the log, so its final estimate is the graph's
    optimum) with the probe factors: GTSAM's optimizer on the same graph gives the same poses to
    1e-9; the iSAM2 engine takes the same factors (to its relinearization schedule)."""
    robot, s = sim
    rows = [20, 60, 100]
    kw = dict(prior=PRIOR, initial=s.truth[0], screen=False, covariance=False, relinearize_tol=1e-10)
    base = run_window(robot, s.t, s.measurements, 10.0, **kw)
    win = run_window(robot, s.t, s.measurements, 10.0, extra_factors=probe_factors(s.truth, rows, offset_m=(0.01, 0, 0)),
                     **kw)
    assert win.engine.startswith("chain + 3 user factor(s)") and not any("motion_break" in f for f in win.flags)
    extra = probe_factors(s.truth, rows, offset_m=(0.01, 0.0, 0.0))
    opt = _poses(_gtsam_optimum(_window_graph(robot, s.t, s.measurements, extra, s.truth[0]), _start(s.truth, s.t)), N)
    _same_pose(win.xyz_rpy, opt, 1e-9)
    assert np.abs(win.xyz_rpy[rows, 0] - base.xyz_rpy[rows, 0]).min() > 1e-3
    gt = run_window(robot, s.t, s.measurements, 10.0, engine="gtsam",
                    extra_factors=probe_factors(s.truth, rows, offset_m=(0.01, 0, 0)), **kw)
    assert gt.engine.startswith("gtsam + 3 user factor(s)")
    _same_pose(gt.xyz_rpy, opt, 1e-9)
    isam = run_window(robot, s.t, s.measurements, 10.0, engine="isam2", relinearize_threshold=1e-6, relinearize_skip=1,
                      extra_factors=probe_factors(s.truth, rows, offset_m=(0.01, 0, 0)),
                      **{k: v for k, v in kw.items() if k != "relinearize_tol"}, relinearize_tol=1e-7)
    assert isam.engine.startswith("isam2 + 3 user factor(s)")
    _same_pose(isam.xyz_rpy, opt, 1e-4)


def _twist_and_pair_factors():
    """A zero-twist prior on sample 40's twist, a factor on sample 55's pose and twist together
    (the twist's linear velocity along the pose's z axis is zero), a stiff zero motion between
    samples 70 and 71, and a factor on both poses and twists of samples 90, 91."""
    def vz_zero(this: gtsam.CustomFactor, values: gtsam.Values, H):
        k0, k1 = this.keys()
        W = values.atVector(k1)
        if H is not None:
            H[0] = np.zeros((1, 6))
            H[1] = np.array([[0, 0, 0, 0, 0, 1.0]])
        return np.array([W[5]])

    def twist_change(this: gtsam.CustomFactor, values: gtsam.Values, H):
        p0, w0, p1, w1 = this.keys()
        d = values.atVector(w1) - values.atVector(w0)
        if H is not None:
            H[0] = np.zeros((6, 6))
            H[1] = -np.eye(6)
            H[2] = np.zeros((6, 6))
            H[3] = np.eye(6)
        return d

    return [gtsam.PriorFactorVector(twist_key(40), np.zeros(6), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)),
            gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 1e-3), [pose_key(55), twist_key(55)], vz_zero),
            gtsam.BetweenFactorPose3(pose_key(70), pose_key(71), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-5)),
            gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(6, 1e-2),
                               [pose_key(90), twist_key(90), pose_key(91), twist_key(91)], twist_change)]


def test_twist_and_consecutive_factors_go_into_the_compiled_window(sim):
    """Factors on twist keys and on two consecutive states join the compiled window's chain (no
    fallback): with a lag longer than the log the window's answer is the graph's optimum, equal
    to GTSAM's optimizer on the same graph to 1e-9; with a 0.5 s lag (the factors are
    marginalized with their states) the compiled window equals the GTSAM engine to 1e-9."""
    robot, s = sim
    kw = dict(prior=PRIOR, initial=s.truth[0], screen=False, covariance=False, relinearize_tol=1e-10)
    win = run_window(robot, s.t, s.measurements, 10.0, extra_factors=_twist_and_pair_factors(), **kw)
    assert win.engine.startswith("chain + 4 user factor(s)") and "GTSAM elimination" not in win.stop_reason
    opt_v = _gtsam_optimum(_window_graph(robot, s.t, s.measurements, _twist_and_pair_factors(), s.truth[0]),
                           _start(s.truth, s.t))
    _same_pose(win.xyz_rpy, _poses(opt_v, N), 1e-9)
    W = np.array([opt_v.atVector(twist_key(k)) for k in range(N)])
    np.testing.assert_allclose(win.twist, W, rtol=0, atol=1e-8)
    base = run_window(robot, s.t, s.measurements, 10.0, **kw)  # the factors hold where they act
    assert np.abs(win.twist[40]).max() < 0.3 * np.abs(base.twist[40]).max(), (win.twist[40], base.twist[40])
    assert abs(win.twist[55, 5]) < 0.3 * abs(base.twist[55, 5]), (win.twist[55], base.twist[55])
    short = {e: run_window(robot, s.t, s.measurements, 0.5, extra_factors=_twist_and_pair_factors(), engine=e,
                           **{**kw, "covariance": True, "relinearize_tol": 1e-3})
             for e in ("chain", "gtsam")}
    assert [str(x) for x in short["chain"].status] == [str(x) for x in short["gtsam"].status]
    _same_pose(short["chain"].xyz_rpy, short["gtsam"].xyz_rpy, 1e-9)
    fin = np.isfinite(short["chain"].covariance)
    np.testing.assert_allclose(short["chain"].covariance[fin], short["gtsam"].covariance[fin], rtol=1e-6,
                               atol=1e-9 * np.abs(short["chain"].covariance[fin]).max())


def test_window_falls_back_to_gtsam_for_a_factor_on_distant_samples(sim):
    """A factor between samples 5 rows apart cannot go into the block-tridiagonal system: the
    window runs on the GTSAM engine (the same fixed-lag schedule, GTSAM's elimination of any
    graph) and says so; with a lag longer than the log it equals GTSAM's optimizer to 1e-9."""
    robot, s = sim
    Tij = pose_from_xyz_rpy(s.truth[30]).between(pose_from_xyz_rpy(s.truth[35]))
    extra = [gtsam.BetweenFactorPose3(pose_key(30), pose_key(35), Tij, gtsam.noiseModel.Isotropic.Sigma(6, 1e-4))]
    kw = dict(prior=PRIOR, initial=s.truth[0], screen=False, covariance=False, relinearize_tol=1e-10)
    r = run_window(robot, s.t, s.measurements, 10.0, extra_factors=extra, **kw)
    assert r.engine.startswith("gtsam + 1 user factor(s)") and "engine: GTSAM elimination" in r.stop_reason
    opt = _poses(_gtsam_optimum(_window_graph(robot, s.t, s.measurements, extra, s.truth[0]), _start(s.truth, s.t)), N)
    _same_pose(r.xyz_rpy, opt, 1e-9)
    short = run_window(robot, s.t, s.measurements, 0.5, extra_factors=extra, **{**kw, "covariance": True})
    assert short.engine.startswith("gtsam +") and np.isfinite(short.xyz_rpy).all()
    assert "skipped" not in short.stop_reason  # both samples were in the window when the factor joined


def test_bad_keys_and_objects_are_refused_naming_the_factor(sim):
    robot, s = sim
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 1.0)
    with pytest.raises(OptionError, match=r"extra_factors\[0\]: key 999"):
        smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, extra_factors=[gtsam.PriorFactorPose3(999, gtsam.Pose3(), noise)])
    with pytest.raises(OptionError, match="twist key"):
        smooth_trajectory(robot, s.t, s.measurements, prior=MotionPrior(model="random_walk"),
                          extra_factors=[gtsam.PriorFactorVector(twist_key(3), np.zeros(6), noise)])
    with pytest.raises(OptionError, match="extra_factors"):
        smooth_trajectory(robot, s.t, s.measurements, prior=PRIOR, extra_factors=[object()])


def test_api_takes_user_factors_in_the_smoothers_only(tmp_path, sim):
    from test_cli_boundary import simulated_log

    import cablepose
    from cablepose.api import estimate_result

    path = simulated_log(tmp_path / "g.csv", 80)
    robot, s = sim
    extra = probe_factors(s.truth, [10])
    est = estimate_result(path, mode="smooth", extra_factors=extra)
    assert "1 user factor" in est.engine
    assert cablepose.pose_key(7) == 14 and cablepose.twist_key(7) == 15
    with pytest.raises(OptionError, match="only mode smooth or window"):
        cablepose.estimate(path, mode="dk", extra_factors=extra)
