"""Physical plausibility of poses: cables leave downward, workspace box, optional statics."""

from pathlib import Path

import numpy as np
import pytest

from cablepose.models.robot import RobotFileError, robot_from_dict
from cablepose.solvers.plausibility import (
    CABLE_ABOVE_EXIT,
    INVALID,
    NEGATIVE_TENSION,
    OUTSIDE_WORKSPACE,
    PlausibilityCheck,
    default_workspace_box,
    describe,
    plausibility_codes,
    workspace_box,
)

DATA = Path(__file__).parent / "data"


def test_default_box_from_the_geometry(robot):
    box = default_workspace_box(robot)
    D = robot.entry_points_m
    np.testing.assert_allclose(box[0, :2], D[:, :2].min(axis=0))
    np.testing.assert_allclose(box[1, :2], D[:, :2].max(axis=0))
    assert box[1, 2] == pytest.approx(D[:, 2].min())
    span = max(np.ptp(D[:, 0]), np.ptp(D[:, 1]))
    assert box[0, 2] == pytest.approx(D[:, 2].min() - span - 0.5)
    # the shipped file declares the same box explicitly
    np.testing.assert_allclose(workspace_box(robot), box, atol=1e-3)


def test_physical_poses_pass_and_mirror_poses_fail(robot):
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-0.4, 0.4, 200), rng.uniform(-0.4, 0.4, 200), rng.uniform(0.2, 0.9, 200),
                         rng.uniform(-0.2, 0.2, (200, 3))])
    assert (plausibility_codes(robot, X) == 0).all()
    M = X.copy()
    M[:, 2] = 2 * robot.entry_points_m[0, 2] - X[:, 2]  # reflected above the pulleys
    codes = plausibility_codes(robot, M)
    assert ((codes & CABLE_ABOVE_EXIT) > 0).all() and ((codes & OUTSIDE_WORKSPACE) > 0).all()
    assert "mirror branch" in describe(codes[0]) and describe(0) == ""


def test_box_only_and_nan_rows(robot):
    X = np.array([[1.5, 0.0, 0.5, 0, 0, 0], [np.nan] * 6, [0.0, 0.0, -3.0, 0, 0, 0]])
    codes = plausibility_codes(robot, X)
    assert codes[0] & OUTSIDE_WORKSPACE and codes[1] == 0 and codes[2] & OUTSIDE_WORKSPACE
    wide = PlausibilityCheck(box=np.array([[-5.0, -5, -5], [5.0, 5, 5]]))
    assert plausibility_codes(robot, X[[0]], check=wide)[0] == 0


def test_rotation_and_position_input_agree(robot):
    from cablepose.models.rotations import rotation_from_rpy

    X = np.array([[0.1, 0.2, 0.5, 0.1, -0.1, 0.3], [0.1, 0.2, 3.0, 0.1, -0.1, 0.3]])
    a = plausibility_codes(robot, X)
    b = plausibility_codes(robot, world_R_platform=rotation_from_rpy(X[:, 3:]), world_p_platform=X[:, :3])
    np.testing.assert_array_equal(a, b)


def test_optional_statics_check_catches_pushing_cables(robot):
    """At the statics equilibrium the least-squares tensions are positive; on the mirror they
    are strongly negative (only the tension test is applied with a huge box here)."""
    from cablepose.sim.statics import tensions_at

    X = np.array([[0.0, 0.0, 0.5, 0.0, 0.0, 0.0], [0.0, 0.0, 3.2, 0.0, 0.0, 0.0]])
    tau, _ = tensions_at(robot, X)
    assert tau[0].min() > 0 and tau[1].min() < -0.1 * robot.mass_kg * 9.81
    check = PlausibilityCheck(statics=True, exit_clearance_m=-np.inf, box=np.array([[-9.0, -9, -9], [9.0, 9, 9]]))
    codes = plausibility_codes(robot, X, check=check)
    assert codes[0] == 0 and codes[1] == NEGATIVE_TENSION
    assert plausibility_codes(robot, X, check=PlausibilityCheck(exit_clearance_m=-np.inf,
                                                               box=check.box))[1] == 0  # statics off by default


def _doc(robot, workspace):
    import tomllib

    doc = tomllib.loads(Path(robot.source).read_text())
    doc.pop("workspace", None)
    if workspace is not None:
        doc["workspace"] = workspace
    return doc


def test_robot_file_workspace_field(robot):
    r = robot_from_dict(_doc(robot, None), "x.toml")
    assert r.workspace_box_m is None
    np.testing.assert_allclose(workspace_box(r), default_workspace_box(r))
    r2 = robot_from_dict(_doc(robot, {"box_min_m": [-1, -1, 0], "box_max_m": [1, 1, 1.5]}), "x.toml")
    np.testing.assert_allclose(workspace_box(r2), [[-1, -1, 0], [1, 1, 1.5]])
    with pytest.raises(RobotFileError, match="workspace: box_min_m must be below"):
        robot_from_dict(_doc(robot, {"box_min_m": [1, -1, 0], "box_max_m": [1, 1, 1.5]}), "x.toml")
    with pytest.raises(RobotFileError, match="workspace: missing field 'box_max_m'"):
        robot_from_dict(_doc(robot, {"box_min_m": [1, -1, 0]}), "x.toml")


def test_batch_flags_and_reseeds_the_mirror(robot):
    """Batch DK from guesses on the mirror branch: every row is re-solved from the IMU/length
    guess (flag reseeded) and lands on the physical branch."""
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.termination import set_b

    d = np.load(DATA / "mirror_jump_li.npz")
    Z, truth = d["Z"][38:], d["truth"][38:]  # rows with yaw: 7 residuals
    G = truth.copy()
    G[:, 2] = 2 * robot.entry_points_m[0, 2] - truth[:, 2]
    term = set_b(robot, 3.0, max_position_std_m=np.inf, max_rotation_std_rad=np.inf)
    off = solve_batch(robot, Z, term, G, sensors="li", plausibility=None)
    assert (off.ok & (off.xyz_rpy[:, 2] > 1.839)).any()  # the mirror fits these rows too
    on = solve_batch(robot, Z, term, G, sensors="li")
    has = np.array([s.has_pose for s in on.status])
    assert not (on.xyz_rpy[has, 2] > 1.839).any()
    moved = off.ok & (off.xyz_rpy[:, 2] > 1.839)
    assert all("reseeded" in f for f in on.flags[moved & on.ok])
    ok = on.ok
    assert ok.sum() >= moved.sum() and np.linalg.norm(on.xyz_rpy[ok, :3] - truth[ok, :3], axis=1).max() < 0.02


def test_compiled_codes_equal_the_numpy_reference(robot):
    """The compiled pass (leverage.plausibility_rows) gives the numpy codes bit for bit on poses
    that hit every branch: plausible, mirrored above the pulleys, outside the box, an attachment
    point inside a pulley circle (invalid model), NaN, and a custom box and clearance."""
    from cablepose.solvers.kernels import available

    if not available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(11)
    n = 3000
    X = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 3.0, n),
                         rng.uniform(-np.pi, np.pi, (n, 3))])
    X[:5] = np.nan
    X[5, 3] = np.nan
    D = robot.entry_points_m
    X[6, :3], X[6, 3:] = D[0] - robot.attachments_m[0], 0.0  # attachment point at the pulley's entry
    for check in (PlausibilityCheck(), PlausibilityCheck(exit_clearance_m=0.05),
                  PlausibilityCheck(box=np.array([[-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]]))):
        ref = plausibility_codes(robot, X, check=check, kernel="numpy")
        got = plausibility_codes(robot, X, check=check, kernel="numba")
        np.testing.assert_array_equal(got, ref)
        assert got.dtype == ref.dtype
        # every code occurs in the sample, so the branches above are all exercised
        assert (ref[7:] == 0).any() and (ref & INVALID).any() and (ref & CABLE_ABOVE_EXIT).any() and (ref & OUTSIDE_WORKSPACE).any()
