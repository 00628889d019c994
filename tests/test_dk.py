"""Per-sample direct kinematics: accuracy, ITC semantics, degenerate samples."""

from pathlib import Path

import gtsam
import numpy as np
import pytest
from conftest import perturbed_guess, random_workspace_poses

from cablepose.solvers.dk import solve_sample, solve_trajectory
from cablepose.models.measurements import predict
from cablepose.models.rotations import pose_from_xyz_rpy, rotation_from_rpy
from cablepose.solvers.plausibility import PlausibilityCheck
from cablepose.solvers.termination import Status, Termination, paper_setting, set_a, set_b

DATA = Path(__file__).parent / "data"


def _h(robot, pose_vec):
    return predict(robot, rotation_from_rpy(pose_vec[3:]), pose_vec[:3]).h[0]


TIGHT = set_a(1e-13, step_tol=1e-14, grad_tol=0.0, name="tight")
#: TIGHT without the std limits (the mirror test pose observes yaw poorly without the IMU yaw)
LOOSE = TIGHT.with_options(max_position_std_m=np.inf, max_rotation_std_rad=np.inf)


@pytest.mark.parametrize("sensors", ["sli", "li"])
def test_noise_free_dk_recovers_pose_from_10cm_20deg_off(robot, sensors):
    rng = np.random.default_rng(20 + len(sensors))
    poses = random_workspace_poses(rng, 50)
    for pose_vec in poses:
        z = _h(robot, pose_vec)
        guess = perturbed_guess(rng, pose_vec, 0.10, 20.0)
        res = solve_sample(robot, z, guess, TIGHT, sensors=sensors)
        assert res.ok, (res.status, res.message)
        truth = pose_from_xyz_rpy(pose_vec)
        assert np.linalg.norm(res.world_T_platform.translation() - truth.translation()) < 1e-9
        assert np.linalg.norm(gtsam.Rot3.Logmap(res.world_T_platform.rotation().between(truth.rotation()))) < 1e-9
        assert res.iterations >= 2


def _noisy_problem(robot, seed=30):
    rng = np.random.default_rng(seed)
    truth = np.array([0.25, -0.3, 0.6, 0.04, -0.05, 0.2])
    z = _h(robot, truth) + rng.normal(size=11) * robot.channel_std
    return truth, z, perturbed_guess(rng, truth, 0.10, 20.0)


def test_set_b_stops_exactly_when_every_residual_is_inside_its_threshold(robot):
    truth, z, guess = _noisy_problem(robot)
    term = set_b(robot, 3.0, step_tol=0.0, grad_tol=0.0)
    final = solve_sample(robot, z, guess, term)
    assert final.status is Status.RESIDUALS
    assert np.all(np.abs(final.residuals) <= term.residual_tol)
    assert final.iterations >= 2
    # every earlier iterate had at least one residual outside its threshold
    for k in range(final.iterations):
        early = solve_sample(robot, z, guess, term.with_options(max_iterations=k))
        assert early.status is Status.MAX_ITERATIONS and early.iterations == k
        assert np.any(np.abs(early.residuals) > term.residual_tol), k
        assert np.isnan(early.xyz_rpy).all()


def test_each_termination_condition_is_reachable(robot):
    truth, z, guess = _noisy_problem(robot)
    tiny = np.full(11, 1e-15)
    # ITC 1: iteration limit
    r1 = solve_sample(robot, z, guess, set_b(robot, thresholds=tiny, step_tol=0, grad_tol=0, max_iterations=1))
    assert r1.status is Status.MAX_ITERATIONS and r1.iterations == 1 and not r1.ok
    # ITC 2: the step is below a (large) step threshold after the first step
    r2 = solve_sample(robot, z, guess, set_b(robot, thresholds=tiny, step_tol=1.0, grad_tol=0))
    assert r2.status is Status.STEP and r2.iterations == 1 and r2.step_norm <= 1.0 and r2.ok
    # ITC 3: gradient small (a huge threshold makes the initial guess stationary)
    r3 = solve_sample(robot, z, guess, set_b(robot, thresholds=tiny, step_tol=0, grad_tol=1e12, min_iterations=0))
    assert r3.status is Status.GRADIENT and r3.iterations == 0
    # the default minimum of one Gauss-Newton step: the same test passes only after a step
    r3m = solve_sample(robot, z, guess, set_b(robot, thresholds=tiny, step_tol=0, grad_tol=1e12))
    assert r3m.status is Status.GRADIENT and r3m.iterations == 1
    # ITC 3 genuinely: noisy data, no residual threshold reachable, tiny step tolerance
    r3b = solve_sample(robot, z, guess, set_b(robot, thresholds=tiny, step_tol=0, grad_tol=1e-4))
    assert r3b.status is Status.GRADIENT and r3b.grad_norm <= 1e-4
    # ITC 4: set A on noise-free data
    r4 = solve_sample(robot, _h(robot, truth), guess, set_a(1e-10, step_tol=0, grad_tol=0))
    assert r4.status is Status.RESIDUAL_NORM and np.linalg.norm(r4.residuals) <= 1e-10
    # ITC 5: set B
    r5 = solve_sample(robot, z, guess, paper_setting("B-3sigma", robot))
    assert r5.status is Status.RESIDUALS


def test_paper_set_a_on_noisy_data_stops_by_step_or_gradient(robot):
    truth, z, guess = _noisy_problem(robot)
    res = solve_sample(robot, z, guess, paper_setting("A", robot))
    assert res.status in (Status.STEP, Status.GRADIENT)
    assert np.linalg.norm(res.xyz_rpy[:3] - truth[:3]) < 0.02


@pytest.mark.parametrize("engine", ["numba", "gtsam"])
def test_result_reports_covariance_condition_and_cost(robot, engine):
    truth, z, guess = _noisy_problem(robot)
    res = solve_sample(robot, z, guess, paper_setting("B-sigma", robot), engine=engine)
    Jw = predict(robot, res.world_T_platform.rotation().matrix(), res.world_T_platform.translation()).J[0] / robot.channel_std[:, None]
    np.testing.assert_allclose(res.covariance, np.linalg.inv(Jw.T @ Jw), rtol=1e-9)
    assert res.condition == pytest.approx(np.linalg.cond(Jw), rel=1e-9)
    rw = res.residuals / robot.channel_std
    assert res.cost == pytest.approx(0.5 * rw @ rw)
    assert res.grad_norm == pytest.approx(np.linalg.norm(Jw.T @ rw))


@pytest.mark.parametrize("engine", ["numba", "gtsam"])
def test_degenerate_samples_are_statuses_not_exceptions(robot, engine):
    truth, z, guess = _noisy_problem(robot)
    term = paper_setting("B-3sigma", robot)
    few = z.copy()
    few[[0, 1, 4, 5, 6, 7]] = np.nan  # 5 residuals left
    cases = {
        Status.TOO_FEW_MEASUREMENTS: solve_sample(robot, few, guess, term, engine=engine),
        Status.RANK_DEFICIENT: solve_sample(robot, z, guess, term, sensors="si", engine=engine),
        Status.NONFINITE_MEASUREMENT: solve_sample(robot, np.where(np.arange(11) == 3, np.inf, z), guess, term,
                                                   engine=engine),
        Status.INVALID_GEOMETRY: solve_sample(
            robot, z, gtsam.Pose3(gtsam.Rot3(), robot.entry_points_m[0] - robot.attachments_m[0]), term, engine=engine
        ),
        Status.DIVERGED: solve_sample(robot, z, guess, term.with_options(max_position_m=0.1), engine=engine),
        Status.MAX_ITERATIONS: solve_sample(robot, z, guess, term.with_options(max_iterations=0), engine=engine),
    }
    for status, res in cases.items():
        assert res.status is status, (status, res.status, res.message)
        assert not res.ok and np.isnan(res.xyz_rpy).all() and res.world_T_platform is None
    assert "infinite" in cases[Status.NONFINITE_MEASUREMENT].message
    assert cases[Status.RANK_DEFICIENT].condition > 1e8


def test_single_missing_measurement_still_solves(robot):
    truth, z, guess = _noisy_problem(robot)
    z2 = z.copy()
    z2[[2, 6, 10]] = np.nan  # one length, one swivel, yaw
    res = solve_sample(robot, z2, guess, paper_setting("B-sigma", robot))
    assert res.ok and res.used.sum() == 8 and np.isnan(res.residuals[[2, 6, 10]]).all()
    assert np.linalg.norm(res.xyz_rpy[:3] - truth[:3]) < 0.03


def test_inputs_are_not_modified(robot):
    truth, z, guess = _noisy_problem(robot)
    z0 = z.copy()
    g = np.concatenate([guess.translation(), [0.0, 0.0, 0.0]])
    g0 = g.copy()
    solve_sample(robot, z, g, paper_setting("B-sigma", robot), sensors="li")
    np.testing.assert_array_equal(z, z0)
    np.testing.assert_array_equal(g, g0)


def test_bad_shapes_raise_clear_errors(robot):
    with pytest.raises(ValueError, match="expected 11 values"):
        solve_sample(robot, np.zeros(10), np.zeros(6), paper_setting("A", robot))
    with pytest.raises(ValueError, match="initial guess"):
        solve_sample(robot, np.zeros(11), np.zeros(5), paper_setting("A", robot))
    with pytest.raises(ValueError, match="exactly one"):
        Termination(name="x")


def test_trajectory_runner_warm_starts_and_survives_bad_samples(robot):
    rng = np.random.default_rng(40)
    N = 30
    path = np.zeros((N, 6))
    path[:, 0] = np.linspace(-0.2, 0.2, N)
    path[:, 2] = 0.6
    path[:, 5] = np.linspace(0.0, 0.2, N)
    Z = np.array([_h(robot, p) for p in path]) + rng.normal(size=(N, 11)) * robot.channel_std
    Z[5, 3] = np.inf  # non-finite
    Z[9, :] = np.nan  # nothing measured
    Z0 = Z.copy()
    traj = solve_trajectory(robot, Z, paper_setting("B-3sigma", robot), initial=path[0] + [0.05, 0, 0, 0, 0, 0.1])
    np.testing.assert_array_equal(Z, Z0)
    assert traj.xyz_rpy.shape == (N, 6) and traj.status.shape == (N,)
    assert traj.status[5] is Status.NONFINITE_MEASUREMENT and traj.status[9] is Status.TOO_FEW_MEASUREMENTS
    assert np.isnan(traj.xyz_rpy[[5, 9]]).all()
    good = traj.ok
    assert good.sum() == N - 2
    err = np.linalg.norm(traj.xyz_rpy[good, :3] - path[good, :3], axis=1)
    assert err.max() < 0.03
    # warm start: after the first sample, most samples need few iterations
    assert np.median(traj.iterations[1:]) <= 1


def test_factor_groupings_give_identical_steps(robot):
    truth, z, guess = _noisy_problem(robot)
    term = paper_setting("B-sigma", robot)
    runs = [solve_sample(robot, z, guess, term, grouping=g) for g in ("channel", "sensor", "sample", "jacobian")]
    for res in runs[1:]:
        assert res.status is runs[0].status and res.iterations == runs[0].iterations
        np.testing.assert_allclose(res.xyz_rpy, runs[0].xyz_rpy, atol=1e-12)
    with pytest.raises(ValueError, match="grouping"):
        solve_sample(robot, z, guess, term, grouping="bogus")


def test_spd_inverse_matches_numpy():
    from cablepose.solvers.uncertainty import spd_inverse

    rng = np.random.default_rng(9)
    J = rng.normal(size=(200, 11, 6)) * np.logspace(0, 3, 6)  # condition numbers up to ~1e6 in J^T J
    H = J.transpose(0, 2, 1) @ J
    np.testing.assert_allclose(spd_inverse(H), np.linalg.inv(H), rtol=1e-8, atol=1e-14)


def test_pose_std_from_covariance_by_hand():
    from cablepose.io.estimates import error_summary, pose_errors
    from cablepose.solvers.uncertainty import pose_std_from_covariance

    cov = np.zeros((1, 6, 6))
    cov[0, 3, 3] = 0.002**2  # body-frame v_x
    cov[0, 0, 0] = 0.01**2  # body-frame omega_x
    # platform yawed by 90 deg: body x is world y; at zero roll/pitch omega_x is d(roll)
    std = pose_std_from_covariance(np.array([[0, 0, 0.5, 0, 0, np.pi / 2]]), cov)
    np.testing.assert_allclose(std[0], [0, 0.002, 0, 0.01, 0, 0], atol=1e-15)
    pos, ang = pose_errors([[0.03, 0.04, 0.5, 0, 0, 0.1]], [[0, 0, 0.5, 0, 0, 0]])
    assert pos[0] == pytest.approx(0.05) and ang[0] == pytest.approx(0.1)
    s = error_summary([[0.03, 0.04, 0.5, 0, 0, 0.1], [np.nan] * 6], [[0, 0, 0.5, 0, 0, 0]] * 2)
    assert s["solved"] == 1 and s["mean_pos_cm"] == pytest.approx(5.0) and s["max_ori_deg"] == pytest.approx(np.rad2deg(0.1))


def test_min_iterations_zero_is_the_paper_algorithm_and_one_always_steps(robot):
    """A guess already inside the ITC-5 thresholds: Algorithm 2 returns it unchanged at 0
    iterations (sample-and-hold); the default takes one step and lands nearer the optimum."""
    truth, z, _ = _noisy_problem(robot)
    opt = solve_sample(robot, z, truth, set_a(1e-13, step_tol=1e-12, grad_tol=0.0))
    near = opt.xyz_rpy + np.array([0.0005, -0.0005, 0.0, 0.0, 0.0, 0.001])
    exact = solve_sample(robot, z, near, set_b(robot, 3.0, min_iterations=0))
    assert exact.status is Status.RESIDUALS and exact.iterations == 0
    np.testing.assert_allclose(exact.xyz_rpy, near, atol=1e-12)
    default = solve_sample(robot, z, near, set_b(robot, 3.0))
    assert default.status is Status.RESIDUALS and default.iterations == 1
    assert np.linalg.norm(default.xyz_rpy - opt.xyz_rpy) < 0.1 * np.linalg.norm(near - opt.xyz_rpy)
    with pytest.raises(ValueError, match="min_iterations"):
        set_b(robot, 3.0, min_iterations=-1)


def test_poorly_determined_pose_is_not_a_solution(robot):
    """li with yaw missing at a pose where 4 lengths + roll + pitch barely observe yaw: the
    pose converges but its own std is far above the limits."""
    d = np.load(DATA / "mirror_jump_li.npz")
    res = solve_sample(robot, d["Z"][12], d["truth"][12], set_b(robot, 3.0), sensors="li")
    assert res.status is Status.POORLY_DETERMINED and not res.ok and res.status.has_pose
    assert np.isfinite(res.xyz_rpy).all() and "poorly determined" in res.message
    sd = np.sqrt(np.diag(res.covariance))
    assert np.sqrt((sd[:3] ** 2).sum()) > np.deg2rad(15) or np.sqrt((sd[3:] ** 2).sum()) > 0.05
    loose = solve_sample(robot, d["Z"][12], d["truth"][12],
                         set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf), sensors="li")
    assert loose.ok


def _mirror_problem(robot):
    """A pose and its mirror branch above the pulleys for sensors li without yaw (6 residuals):
    the mirror is found by DK from a reflected guess with the plausibility check off."""
    truth = np.array([0.1, -0.2, 0.55, 0.05, -0.03, 0.1])
    z = _h(robot, truth)
    z[robot.n_cables : 2 * robot.n_cables] = np.nan  # li
    z[-1] = np.nan  # yaw dropout: 6 residuals
    guess = truth.copy()
    guess[2] = 2 * robot.entry_points_m[0, 2] - truth[2]
    mirror = solve_trajectory(robot, z[None], LOOSE, guess, plausibility=None)
    return truth, z, guess, mirror


def test_constructed_mirror_pose_is_flagged_and_reseeded(robot):
    from cablepose.solvers.plausibility import CABLE_ABOVE_EXIT, OUTSIDE_WORKSPACE, plausibility_codes

    truth, z, guess, mirror = _mirror_problem(robot)
    assert mirror.ok[0] and mirror.xyz_rpy[0, 2] > robot.entry_points_m[:, 2].min()  # the mirror fits the data
    code = plausibility_codes(robot, mirror.xyz_rpy)[0]
    assert code & CABLE_ABOVE_EXIT and code & OUTSIDE_WORKSPACE
    assert plausibility_codes(robot, truth[None])[0] == 0
    fixed = solve_trajectory(robot, z[None], LOOSE, guess)
    assert fixed.ok[0] and "reseeded" in fixed.flags[0]
    np.testing.assert_allclose(fixed.xyz_rpy[0, :3], truth[:3], atol=1e-6)


def test_implausible_when_reseeding_cannot_help(robot):
    """A workspace box that excludes the true pose: the warm-started and the re-seeded solutions
    are both implausible, so the row gets ``implausible`` and a NaN pose, never a success."""
    truth, z, guess, _ = _mirror_problem(robot)
    box = PlausibilityCheck(box=np.array([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.5]]))  # truth z = 0.55
    traj = solve_trajectory(robot, np.tile(z, (3, 1)), LOOSE, truth, plausibility=box)
    assert all(s is Status.IMPLAUSIBLE for s in traj.status)
    assert np.isnan(traj.xyz_rpy).all() and np.isnan(traj.covariance).all()
    assert all("outside the workspace box" in m and "implausible" in f for m, f in zip(traj.message, traj.flags))


def test_mirror_jump_after_yaw_dropout_is_prevented(robot):
    """80 rows of the README's realistic log (sensors li, seed 1, rows 197440-197519) around an
    IMU yaw dropout: warm-started from the pose main had there, the paper's Algorithm 2 jumps to
    the mirror branch above the pulleys (where it then stayed for 850 s)."""
    d = np.load(DATA / "mirror_jump_li.npz")
    Z, truth = d["Z"], d["truth"]
    ztop = robot.entry_points_m[:, 2].min()
    paper = paper_setting("B-3sigma", robot)
    old = solve_trajectory(robot, Z, paper, d["initial_warm"], sensors="li", plausibility=None, faults=None,
                           loss="none")
    assert (old.ok & (old.xyz_rpy[:, 2] > ztop)).sum() > 20  # the defect, reproduced: "solved" above the pulleys
    from cablepose.solvers.plausibility import plausibility_codes

    for term in (set_b(robot, 3.0), paper):
        for start in (d["initial_warm"], d["initial"]):
            traj = solve_trajectory(robot, Z, term, start, sensors="li")
            has = np.array([s.has_pose for s in traj.status])
            assert not (traj.xyz_rpy[:, 2] > ztop).any()
            assert (plausibility_codes(robot, traj.xyz_rpy[has]) == 0).all()
    traj = solve_trajectory(robot, Z, set_b(robot, 3.0), d["initial"], sensors="li")
    ok = traj.ok
    assert ok.sum() >= 40
    assert np.linalg.norm(traj.xyz_rpy[ok, :3] - truth[ok, :3], axis=1).max() < 0.02


def test_scalar_stop_code_equals_the_vectorized_rule(robot):
    from cablepose.solvers.termination import stop_code, stop_codes

    rng = np.random.default_rng(5)
    terms = [set_b(robot, 3.0), set_b(robot, 1.0, min_iterations=2, max_iterations=3), set_a(1e-3, min_iterations=0),
             set_a(1e-2, step_tol=1e-3, grad_tol=1e-2, max_iterations=1, min_iterations=2)]
    for term in terms:
        for _ in range(300):
            k = int(rng.integers(0, 5))
            step = float(rng.choice([np.inf, 10 ** rng.uniform(-6, 0)]))
            grad = float(10 ** rng.uniform(-6, 1))
            r = rng.normal(size=11) * robot.channel_std * rng.uniform(0.1, 4)
            used = rng.random(11) > 0.2
            r[~used] = np.nan
            vec = int(stop_codes(term, np.array([k]), np.array([step]), np.array([grad]), r[None], used[None])[0])
            assert stop_code(term, k, step, grad, r, used) == vec, (term.name, k, step, grad)


def _log(robot, errors: str, samples: int, faulty: bool):
    """The eq. 18 path at 100 Hz; ``faulty``: spikes on l1 and sigma2, a dead l2 and a slip of l3."""
    from dataclasses import replace

    from cablepose.sim import faults as inject
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    traj = paper_trajectory(rate_hz=100.0)
    traj = replace(traj, t=traj.t[:samples], controlled=traj.controlled[:samples])
    sim = simulate(robot, traj, load_errors(robot, shipped_errors(errors)), seed=5)
    t, Z = sim.t, sim.measurements
    if faulty:
        Z = inject.spikes(robot, t, Z, "l1", fraction=0.03, magnitude_m=0.10, seed=1).measurements
        Z = inject.spikes(robot, t, Z, "sigma2", fraction=0.03, magnitude_deg=30.0, seed=2).measurements
        Z = inject.dead(robot, t, Z, "l2", 150, 60).measurements
        Z = inject.slip(robot, t, Z, "l3", 350, offset_m=0.02).measurements
    return t, Z


@pytest.mark.parametrize("errors,faulty", [("none", False), ("realistic", False), ("realistic", True)])
def test_compiled_engine_equals_the_gtsam_step_along_a_log(robot, errors, faulty):
    """The default engine (the whole sample in one compiled call) against the reference (each step
    GTSAM's solve of one JacobianFactor), through the runner with every default (re-seeding, fault
    detection and gate): the same statuses, iterations, messages and flags, poses to 1e-12."""
    pytest.importorskip("numba")
    t, Z = _log(robot, errors, 500, faulty)
    for sensors in ("sli", "li"):
        for term in (set_b(robot, 3.0), paper_setting("B-3sigma", robot), set_a(1e-8)):
            ref = solve_trajectory(robot, Z, term, sensors=sensors, t=t, engine="gtsam")
            new = solve_trajectory(robot, Z, term, sensors=sensors, t=t, engine="numba")
            what = (errors, faulty, sensors, term.name)
            assert list(new.status) == list(ref.status), what
            np.testing.assert_array_equal(new.iterations, ref.iterations, err_msg=str(what))
            assert list(new.message) == list(ref.message) and list(new.flags) == list(ref.flags), what
            np.testing.assert_allclose(new.xyz_rpy, ref.xyz_rpy, rtol=0, atol=1e-12, err_msg=str(what))
            np.testing.assert_allclose(new.residuals, ref.residuals, rtol=0, atol=1e-12, err_msg=str(what))
            np.testing.assert_allclose(new.condition, ref.condition, rtol=1e-9, err_msg=str(what))
            np.testing.assert_allclose(new.cost, ref.cost, rtol=1e-8, atol=1e-12, err_msg=str(what))
            np.testing.assert_allclose(new.step_norm, ref.step_norm, rtol=1e-6, atol=1e-13, err_msg=str(what))
            scale = np.nanmax(np.abs(ref.covariance), axis=(1, 2), keepdims=True)
            np.testing.assert_allclose(new.covariance / scale, ref.covariance / scale, rtol=0, atol=1e-8,
                                       err_msg=str(what))
            assert ref.ok.sum() > 0.8 * len(Z)  # the comparison is over real solutions


@pytest.mark.parametrize("sensors", ["sli", "sl"])
def test_compiled_step_is_gtsams_jacobian_factor_solve(robot, sensors):
    """One Gauss-Newton step from 10 cm / 20 deg off (ITC 4 with a huge T_r stops right after it):
    the compiled QR step and retract equal GTSAM's JacobianFactor solve and Pose3.retract, also with
    sensors sl, whose whitened Jacobian is about 20x worse conditioned (50-150 against 6-8)."""
    pytest.importorskip("numba")
    rng = np.random.default_rng(71)
    one_step = set_a(1e9, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    conds = []
    for pose_vec in random_workspace_poses(rng, 40):
        z = _h(robot, pose_vec) + rng.normal(size=11) * robot.channel_std
        guess = perturbed_guess(rng, pose_vec, 0.10, 20.0)
        ref = solve_sample(robot, z, guess, one_step, sensors=sensors, engine="gtsam")
        new = solve_sample(robot, z, guess, one_step, sensors=sensors, engine="numba")
        assert ref.iterations == new.iterations == 1 and ref.status is new.status is Status.RESIDUAL_NORM
        assert new.step_norm > 1e-3  # a real step was taken
        np.testing.assert_allclose(new.xyz_rpy, ref.xyz_rpy, rtol=0, atol=1e-12)
        assert new.condition == pytest.approx(ref.condition, rel=1e-10)
        conds.append(ref.condition)
    assert max(conds) > (100 if sensors == "sl" else 5)


def test_engine_is_validated(robot):
    truth, z, guess = _noisy_problem(robot)
    with pytest.raises(ValueError, match="engine"):
        solve_sample(robot, z, guess, set_b(robot), engine="bogus")
    with pytest.raises(ValueError, match="engine"):
        solve_trajectory(robot, z[None], set_b(robot), engine="bogus")
