"""The swivel-stiction rule of the smoothers' dynamics solve from the robot file (issue 21): the
``[dynamics]`` keys ``stiction_tension_n``, ``stiction_autocorrelation``, ``stiction_min_pairs``
and ``stiction_std_scale`` (defaults 30 N, 0.5, 50, 30x), checked with errors naming the key, and
a file's value changes what the dynamics solve widens."""

import re

import numpy as np
import pytest

from cablepose.errors import RobotFileError
from cablepose.models.robot import STICTION_DEFAULTS, default_robot_path, load_robot


def _robot_file(tmp_path, lines: str):
    text = default_robot_path().read_text()
    assert "\n[dynamics]\n" in text
    path = tmp_path / "robot.toml"
    path.write_text(text.replace("\n[dynamics]\n", "\n[dynamics]\n" + lines + "\n", 1))
    return path


def test_defaults_and_the_files_values(tmp_path):
    robot = load_robot()
    assert STICTION_DEFAULTS == {"stiction_tension_n": 30.0, "stiction_autocorrelation": 0.5,
                                 "stiction_min_pairs": 50, "stiction_std_scale": 30.0}
    assert {k: getattr(robot, k) for k in STICTION_DEFAULTS} == STICTION_DEFAULTS
    r = load_robot(_robot_file(tmp_path, "stiction_tension_n = 12.5\nstiction_autocorrelation = 0.8\n"
                                         "stiction_min_pairs = 20\nstiction_std_scale = 1"))
    assert (r.stiction_tension_n, r.stiction_autocorrelation, r.stiction_min_pairs, r.stiction_std_scale) == \
        (12.5, 0.8, 20, 1.0)
    assert isinstance(r.stiction_min_pairs, int)


@pytest.mark.parametrize("line, words", [
    ("stiction_tension_n = -1.0", ["dynamics.stiction_tension_n", ">= 0"]),
    ("stiction_tension_n = \"30\"", ["dynamics.stiction_tension_n", "number"]),
    ("stiction_autocorrelation = 1.5", ["dynamics.stiction_autocorrelation", "0 to 1"]),
    ("stiction_min_pairs = 1", ["dynamics.stiction_min_pairs", ">= 2"]),
    ("stiction_min_pairs = 50.5", ["dynamics.stiction_min_pairs", "whole number"]),
    ("stiction_std_scale = 0.5", ["dynamics.stiction_std_scale", ">= 1"]),
    ("stiction_std_scale = nan", ["dynamics.stiction_std_scale", "finite"]),
    ("stiction_scale = 30", ["stiction_scale", "did you mean"]),
])
def test_bad_values_name_the_key(tmp_path, line, words):
    with pytest.raises(RobotFileError) as err:
        load_robot(_robot_file(tmp_path, line))
    msg = str(err.value)
    assert "\n" not in msg and "robot.toml" in msg and all(w in msg for w in words), msg


def test_a_files_values_change_what_is_widened(tmp_path):
    """Quasi-static sl with ``realistic`` errors: by default the two low-tension swivels are held
    (their residuals' lag-1 autocorrelation 0.8-0.9) and widened; a file that asks for an
    autocorrelation of 1 (never), more pairs than the log has or no widening leaves them as they
    are, a lower stiction band widens fewer readings, a smaller factor widens them by it, and the smoother's
    ``physics`` (the provenance's) says which rule ran."""
    from cablepose.sim.errors import load_errors, shipped_errors
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.smoothing.smoother import smooth_trajectory

    robot = load_robot()
    sim = simulate(robot, paper_trajectory(rate_hz=100.0, duration_s=10.0),
                   load_errors(robot, shipped_errors("realistic")), seed=2)

    def widened(r):
        res = smooth_trajectory(r, sim.t, sim.measurements, sensors="sl", dynamics=True)
        return res.physics["stiction_widened_swivels"], res.physics["stiction_rule"], res

    names, rule, default = widened(robot)
    assert names == "sigma2,sigma4" and rule == STICTION_DEFAULTS
    for lines in ("stiction_autocorrelation = 1.0", "stiction_std_scale = 1.0",
                  "stiction_min_pairs = 100000"):
        r = load_robot(_robot_file(tmp_path, lines))
        names, rule, res = widened(r)
        key, value = (s.strip() for s in lines.split("="))
        assert names == "" and rule[key] == float(value), (lines, names, rule)
        assert "widened" not in res.stop_reason
        assert not np.allclose(res.xyz_rpy, default.xyz_rpy)  # the readings' weight changed the poses
    r = load_robot(_robot_file(tmp_path, "stiction_std_scale = 4.0"))
    names, rule, res = widened(r)
    assert names == "sigma2,sigma4" and "widened 4x" in res.stop_reason

    def count(res):
        return int(re.search(r"(\d+) low-tension swivel reading", res.stop_reason).group(1))

    low = widened(load_robot(_robot_file(tmp_path, "stiction_tension_n = 5.0")))[2]
    assert 0 < count(low) < count(default)
