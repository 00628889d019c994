"""The smoother's statics rows and swivels held by pulley friction (issue 19's fault matrix with
``statics="auto"``): the statics rows tie the tilt to the position, so a low-tension swivel held
by stiction (a correlated error, not the white noise its std declares) moved the position; its
readings are widened as in the dynamics solve (smoother ``DYNAMICS_STICTION_*``). On the fault
matrix's 20 Hz log (eq. 18 path, realistic errors, sli) the statics rows made the smoother's
position 0.3% worse (0.0629 -> 0.0631 cm; dead_l1's faulty rows 0.125 -> 0.129 cm); with the held
swivels widened it is 0.028 cm, and without stiction in the simulation 0.026."""

import numpy as np
import pytest

from cablepose.sim.errors import load_errors
from cablepose.sim.faults import jump
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.smoothing.params import SmootherParams
from cablepose.smoothing.smoother import smooth_trajectory

RATE_HZ = 73891 / 3650.0  # the paper's (the fault matrix's) rate
ROWS = 1500


def _errors_cm(res, truth):
    return 100.0 * np.linalg.norm(res.xyz_rpy[:, :3] - truth[:, :3], axis=1)


def _smooth(robot, t, Z, statics: bool):
    p = SmootherParams(sensors="sli", statics=statics, statics_motion=statics, marginals=True)
    return smooth_trajectory(robot, t, Z, params=p)


@pytest.fixture(scope="module")
def paper_log(robot):
    full = paper_trajectory(rate_hz=RATE_HZ)
    traj = Trajectory(full.t[:ROWS], full.controlled[:ROWS], full.description)
    errors = load_errors(robot, "realistic")
    return traj, errors, simulate(robot, traj, errors, seed=1)


def test_statics_rows_do_not_pass_a_held_swivel_to_the_position(robot, paper_log):
    """With the statics rows the position is better than without them, and the held swivels are
    named in the solver's note; before, the statics rows made it worse (1.003x on 4,000 rows)."""
    _, _, sim = paper_log
    off = _smooth(robot, sim.t, sim.measurements, False)
    on = _smooth(robot, sim.t, sim.measurements, True)
    e_off, e_on = _errors_cm(off, sim.truth), _errors_cm(on, sim.truth)
    assert np.nanmean(e_on) < 0.7 * np.nanmean(e_off)
    assert "widened 30x in the statics solve (stiction)" in on.stop_reason
    # the widened swivels leave the std honest: every position within 3 std
    std = np.sqrt(np.diagonal(on.covariance, axis1=1, axis2=2)[:, 3:])
    assert (np.abs(on.xyz_rpy[:, :3] - sim.truth[:, :3]) <= 3.0 * std).all(axis=1).mean() > 0.99


def test_widened_swivels_stay_widened_after_the_motion_prior_is_loosened(robot, paper_log, monkeypatch):
    """A 25 cm jump (the fault matrix's jump_25cm) loosens the motion prior at the jump, which
    builds the smoother's problem again: the widened readings lost their widening there, and the
    statics rows' gain was gone on that log (0.0702 cm without them, 0.0705 with them). The q
    estimate's step test is off here (it finds this jump and gives its interval the loosest q
    itself, so no loosening is needed): a jump it does not see."""
    import cablepose.smoothing.psd as psd

    monkeypatch.setattr(psd, "_jump_transitions", lambda *a, **k: np.zeros(0, dtype=int))
    traj, errors, _ = paper_log
    fault = jump(robot, traj, errors, 1, ROWS // 2, offset_m=(0.0, 0.0, 0.25))
    off = _smooth(robot, fault.t, fault.measurements, False)
    on = _smooth(robot, fault.t, fault.measurements, True)
    assert "motion prior loosened" in on.stop_reason
    e_off, e_on = _errors_cm(off, fault.truth), _errors_cm(on, fault.truth)
    assert np.nanmean(e_on) < 0.7 * np.nanmean(e_off)


def test_the_gate_judges_a_widened_swivel_by_the_files_std(robot):
    """The fault matrix's clean log (4,000 rows): every row is solved, and each simulated swivel
    spike beyond 6 std of the file's at the truth (the ``realistic`` errors' 2 deg spikes) has
    its reading dropped. Judged with the widened std, the gate kept the sigma3 spike of row 3143
    (a held swivel) and the final consistency check (the file's std) refused that row
    ``inconsistent``, as the smoother without the statics rows did before the motion prior's
    loosening had its own re-solve budget."""
    from cablepose.smoothing.smoother import measurement_residuals

    full = paper_trajectory(rate_hz=RATE_HZ)
    traj = Trajectory(full.t[:4000], full.controlled[:4000], full.description)
    sim = simulate(robot, traj, load_errors(robot, "realistic"), seed=1)
    res = _smooth(robot, sim.t, sim.measurements, True)
    assert all(s.ok for s in res.status)
    u = measurement_residuals(robot, sim.truth, sim.measurements)[0] / robot.channel_std
    n = robot.n_cables
    rows, cols = np.nonzero(np.abs(np.nan_to_num(u[:, n:2 * n])) > 6.0)
    assert 3143 in rows
    for i, c in zip(rows, cols):
        assert f"dropped:{robot.channel_names[n + c]}" in res.flags[i], (i, res.flags[i])
