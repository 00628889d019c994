"""Result objects give the CLI's estimate table and pose-order std directly (issue 10 item 7)."""

import numpy as np

import pytest

import cablepose
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.solvers.dk import solve_sample, solve_trajectory
from cablepose.solvers.termination import paper_setting
from cablepose.smoothing.smoother import smooth_trajectory


@pytest.fixture(scope="module")
def noisy(robot):
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[20000:20060], full.controlled[20000:20060], full.description)
    return simulate(robot, tr, load_errors(robot, "table3_gaussian"), seed=4)


def test_to_frame_and_pose_std_methods_match_the_api(robot, noisy):
    term = paper_setting("B-3sigma", robot)
    Z = noisy.measurements[:60]
    traj = solve_trajectory(robot, Z, term)
    f = traj.to_frame(robot, noisy.t[:60])
    assert len(f) == 60 and list(f["t"]) == list(noisy.t[:60])
    assert f.equals(cablepose.to_frame(traj, robot, noisy.t[:60]))
    np.testing.assert_array_equal(traj.pose_std(), cablepose.pose_std(traj))
    one = solve_sample(robot, Z[0], initial=noisy.truth[0], termination=term)
    assert len(one.to_frame(robot)) == 1 and one.pose_std().shape == (6,)
    sm = smooth_trajectory(robot, noisy.t[:60], Z, marginals=True)
    fs = sm.to_frame(robot, noisy.t[:60])
    assert (fs["mode"] == "smooth").all() and np.allclose(fs[["std_x", "std_y", "std_z"]].to_numpy(),
                                                           sm.pose_std()[:, :3])
