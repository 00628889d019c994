"""The solvers' parameter objects: one definition of each setting, built from the run
configuration by the pipeline; keywords of the same names replace single fields."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from cablepose import pipeline
from cablepose.config import Config
from cablepose.smoothing.params import WINDOW_OPTIONS, SmootherParams, WindowParams
from cablepose.smoothing.smoother import smooth_trajectory
from cablepose.smoothing.window import SlidingWindow, run_window
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.dk import solve_trajectory
from cablepose.solvers.params import BatchParams, DKParams
from cablepose.solvers.termination import set_b


@pytest.fixture(scope="module")
def small_log(robot):
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory

    return simulate(robot, paper_trajectory(samples=60), load_errors(robot, "realistic"), seed=3)


@pytest.mark.parametrize("entry", [solve_trajectory, solve_batch, smooth_trajectory, run_window])
def test_an_unknown_keyword_is_a_type_error_naming_it_and_the_fields(robot, entry):
    Z = np.zeros((2, robot.n_channels))
    args = (robot, np.arange(2.0), Z) if entry in (smooth_trajectory, run_window) else (robot, Z, set_b(robot, 3.0))
    with pytest.raises(TypeError, match=r"'sensor'.*sensors"):
        entry(*args, sensor="li")


def test_params_of_another_type_are_refused(robot):
    with pytest.raises(TypeError, match="BatchParams"):
        solve_batch(robot, np.zeros((2, robot.n_channels)), set_b(robot, 3.0), params=DKParams())


def test_replace_checks_names_and_keeps_the_original():
    p = SmootherParams()
    q = p.replace(max_iterations=5)
    assert (p.max_iterations, q.max_iterations) == (20, 5)
    with pytest.raises(TypeError, match="max_iteration"):
        p.replace(max_iteration=5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.max_iterations = 3  # type: ignore[misc]


def test_keywords_and_the_params_object_solve_the_same(robot, small_log):
    term = set_b(robot, 3.0)
    Z = small_log.measurements
    a = solve_batch(robot, Z, term, sensors="li", guess_stride=7, t=small_log.t)
    b = solve_batch(robot, Z, term, params=BatchParams(sensors="li", guess_stride=7), t=small_log.t)
    np.testing.assert_array_equal(a.xyz_rpy, b.xyz_rpy)
    assert list(a.status) == list(b.status)
    c = solve_trajectory(robot, Z[:20], term, params=DKParams(sensors="li"), sensors="sli")  # keyword wins
    d = solve_trajectory(robot, Z[:20], term, sensors="sli")
    np.testing.assert_array_equal(c.xyz_rpy, d.xyz_rpy)


def test_the_window_options_are_the_sliding_windows_keywords_with_its_defaults():
    sig = inspect.signature(SlidingWindow.__init__).parameters
    defaults = WindowParams()
    for name in WINDOW_OPTIONS:
        assert name in sig, name
        assert getattr(defaults, name) == sig[name].default, name
    assert defaults.lag_s == sig["lag_s"].default


def test_the_pipeline_builds_the_params_from_the_configuration(robot):
    c = Config.from_options(mode="batch", sensors="li", guess_stride=7, loss="huber", no_fault_detection=True)
    b = pipeline.batch_params(c, robot, "numpy")
    assert (b.sensors, b.guess_stride, b.loss, b.faults, b.kernel) == ("li", 7, "huber", None, "numpy")
    d = pipeline.dk_params(Config.from_options(no_plausibility=True, fault_gate=4.0), robot)
    assert d.plausibility is None and d.faults.gate == 4.0 and d.sensors == "sli"
    s = pipeline.smoother_params(Config.from_options(mode="smooth", no_marginals=True, engine="gtsam",
                                                     max_std=(2.0, 3.0)), robot)
    assert (s.marginals, s.implementation) == (False, "gtsam")
    np.testing.assert_allclose(s.max_std, (0.02, np.radians(3.0)))
    assert s.init_termination.max_position_std_m == np.inf  # the smoothers judge their own rows
    w = pipeline.window_params(Config.from_options(mode="window", lag=2.5, prior_model="random_walk"), robot)
    assert (w.lag_s, w.prior.model, w.engine, w.covariance) == (2.5, "random_walk", None, True)
