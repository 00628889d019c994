"""A long time gap restarts the sliding window (motion prior and q learned anew; the sensors'
systematic errors measured over the whole log): rows on both sides are solved as without the gap."""

import numpy as np
import pytest

from cablepose.sim.errors import load_errors, shipped_errors
from cablepose.smoothing.window import gap_cuts, run_window
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.termination import set_b


@pytest.fixture(scope="module")
def paused(robot):
    """400 rows at 100 Hz of a realistic free swing with a 1-hour pause after row 200 (before
    the restart, the window left 399 of these rows unsolved, those before the pause included)."""
    from cablepose.sim.dynamics import simulate_swing

    sim = simulate_swing(robot, 3.99, 100.0, load_errors(robot, shipped_errors("realistic")), seed=3)
    assert len(sim) == 400
    t = sim.t.copy()
    t[200:] += 3600.0
    return sim, t


def test_gap_cuts_find_the_pause_only(paused):
    sim, t = paused
    assert list(gap_cuts(t, 1.0)) == [200]
    assert gap_cuts(sim.t, 1.0).size == 0
    assert gap_cuts(np.array([0.0, np.nan, 5.0]), 1.0).tolist() == [2]
    assert gap_cuts(np.array([0.0]), 1.0).size == 0


def test_window_solves_every_row_dk_solves_across_a_one_hour_pause(robot, paused):
    sim, t = paused
    dk = solve_batch(robot, sim.measurements, set_b(robot, 3.0), t=t)
    win = run_window(robot, t, sim.measurements, 1.0)
    assert win.xyz_rpy.shape == (400, 6)
    assert dk.ok.sum() >= 390
    # every row dk solves is solved (smoothed, within the std limits). The sensors' systematic errors are measured
    # once over all the rows: measured on the 2 s after the pause alone, the AHRS latency came out 25 ms (13 ms
    # over the whole log) and its share of the std left two fast-swinging rows at 1.7 deg, poorly determined
    assert win.ok[dk.ok].all(), np.flatnonzero(dk.ok & ~win.ok)
    assert win.stop_reason.count("std includes the errors that do not average out") == 1  # measured once
    err = np.linalg.norm(win.xyz_rpy[:, :3] - sim.truth[:, :3], axis=1)
    assert err[win.ok].max() < 0.01
    # ... as the same rows without the pause
    ref = run_window(robot, sim.t, sim.measurements, 1.0)
    far = np.r_[0:150, 250:400]  # away from the seam (the window without the pause smooths across it)
    np.testing.assert_allclose(win.xyz_rpy[far, :3], ref.xyz_rpy[far, :3], atol=3e-3)
    assert "restarted after 1 time gap" in win.stop_reason


def test_user_factors_keep_their_rows_across_a_pause(robot, paused):
    """With the user's factors the window restarts at the pause as well: the factors keep the log's
    keys (row k is sample k on both sides), a factor spanning the pause is skipped and counted,
    and every row dk solves is solved."""
    import gtsam

    from cablepose.smoothing.motion import pose_key

    sim, t = paused
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 2e-4)

    def probe(point, this, values, H):
        T = values.atPose3(this.keys()[0])
        if H is not None:
            H[0] = np.hstack([np.zeros((3, 3)), T.rotation().matrix()])
        return T.translation() - point

    from functools import partial

    rows = (50, 300)
    factors = [gtsam.CustomFactor(noise, [pose_key(k)], partial(probe, sim.truth[k, :3] + np.array([0.005, 0, 0])))
               for k in rows]
    factors.append(gtsam.BetweenFactorPose3(pose_key(199), pose_key(200), gtsam.Pose3(),
                                            gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    dk = solve_batch(robot, sim.measurements, set_b(robot, 3.0), t=t)
    base = run_window(robot, t, sim.measurements, 1.0)
    win = run_window(robot, t, sim.measurements, 1.0, extra_factors=factors)
    assert win.engine.startswith("chain + 3 user factor(s)")
    assert "restarted after 1 time gap" in win.stop_reason and "1 user factor(s) skipped" in win.stop_reason
    assert win.ok[dk.ok].all(), np.flatnonzero(dk.ok & ~win.ok)
    moved = win.xyz_rpy[list(rows), 0] - base.xyz_rpy[list(rows), 0]
    assert (moved > 1e-3).all(), moved  # each probe pulls its own row, on its side of the pause
