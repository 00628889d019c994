import tomllib

import numpy as np
import pytest

from cablepose.models.robot import RobotFileError, default_robot_path, load_robot, robot_from_dict


def _doc():
    return tomllib.loads(default_robot_path().read_text())


def test_shipped_prototype_matches_tables_1_to_3(robot):
    assert robot.n_cables == 4
    np.testing.assert_allclose(robot.entry_points_m[2], [-1.068, 1.155, 1.839])
    np.testing.assert_allclose(robot.attachments_m[0], [0.075, -0.075, 0.280])
    np.testing.assert_allclose(robot.pulley_axes_world[3], [[0, 0, -1], [0, -1, 0], [-1, 0, 0]])
    np.testing.assert_allclose(robot.radii_m, 0.03)
    assert robot.mass_kg == pytest.approx(12.966)
    np.testing.assert_allclose(robot.center_of_mass_m, [0, 0, 0.173])
    np.testing.assert_allclose(robot.length_std_m, [0.0039, 0.0026, 0.0010, 0.0015])
    np.testing.assert_allclose(np.rad2deg(robot.swivel_std_rad), [0.22, 0.62, 0.28, 0.38])
    np.testing.assert_allclose(np.rad2deg(robot.attitude_std_rad), [0.30, 0.16, 0.35])
    assert robot.channel_names == ("l1", "l2", "l3", "l4", "sigma1", "sigma2", "sigma3", "sigma4", "roll", "pitch", "yaw")
    assert robot.controlled_coordinates == ("x", "y", "z", "yaw")


def _write(tmp_path, doc_text):
    p = tmp_path / "robot.toml"
    p.write_text(doc_text)
    return p


@pytest.mark.parametrize(
    "old,new,needle",
    [
        ("pulley_y = [0.0, 1.0, 0.0]\npulley_z = [1.0, 0.0, 0.0]\nradius_m = 0.03\nattachment_m = [0.075, 0.075",
         "pulley_y = [0.0, 0.8, 0.6]\npulley_z = [1.0, 0.0, 0.0]\nradius_m = 0.03\nattachment_m = [0.075, 0.075",
         "cables[1] (cable 2)"),
        ("pulley_z = [-1.0, 0.0, 0.0]\nradius_m = 0.03\nattachment_m = [-0.075, 0.075",
         "pulley_z = [1.0, 0.0, 0.0]\nradius_m = 0.03\nattachment_m = [-0.075, 0.075",
         "cables[2] (cable 3): pulley frame is left-handed"),
        ("radius_m = 0.03\nattachment_m = [-0.075, -0.075", "radius_m = -0.01\nattachment_m = [-0.075, -0.075",
         "cables[3] (cable 4).radius_m: must be >= 0"),
        ("entry_point_m = [1.068, -1.155, 1.839]", "entry_point_m = [1.068, nan, 1.839]",
         "cables[0] (cable 1).entry_point_m: every number must be finite"),
        ("length_std_m = [0.0039, 0.0026, 0.0010, 0.0015]", "length_std_m = [0.0039, 0.0026, 0.0010]",
         "sensors.length_std_m: expected one entry per cable (4 cables), got 3"),
        ("swivel_std_deg = [0.22, 0.62, 0.28, 0.38]", "swivel_std_deg = [0.22, 0.62, 0.28, inf]",
         "sensors.swivel_std_deg[3] (cable 4): must be finite"),
        ("mass_kg = 12.966", "mass = 12.966", "[platform]: unknown field 'mass'; did you mean 'mass_kg'?"),
        ("attitude_bias_std_deg = [0.30, 0.16, 0.35]", "attitude_bias_std_deg = [0.30, -0.1, 0.35]",
         "sensors.attitude_bias_std_deg: [roll, pitch, yaw] levels must be >= 0"),
        ("attitude_bias_std_deg = [0.30, 0.16, 0.35]", "attitude_bias_std_deg = [0.30, 0.16]",
         "sensors.attitude_bias_std_deg: expected a list of 3 numbers"),
    ],
)
def test_invalid_robot_files_name_file_field_and_cable(tmp_path, old, new, needle):
    text = default_robot_path().read_text()
    assert old in text
    path = _write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(RobotFileError) as exc:
        load_robot(path)
    assert str(path) in str(exc.value)
    assert needle in str(exc.value)


def test_attitude_bias_level_defaults_to_the_attitude_std(tmp_path):
    """``attitude_bias_std_deg`` absent: the AHRS's declared bias level is its std (every part of a
    fused filter's error may be slow); given: its value, [0, 0, 0] for a white AHRS; the encoders'
    levels are always 0 (measured from the residuals instead)."""
    text = default_robot_path().read_text()
    line = "attitude_bias_std_deg = [0.30, 0.16, 0.35]\n"
    assert line in text
    absent = load_robot(_write(tmp_path, text.replace(line, "")))
    np.testing.assert_allclose(absent.channel_bias_std[-3:], absent.attitude_std_rad)
    white = load_robot(_write(tmp_path, text.replace(line, "attitude_bias_std_deg = [0, 0, 0.5]\n")))
    np.testing.assert_allclose(white.channel_bias_std, np.r_[np.zeros(8), 0.0, 0.0, np.deg2rad(0.5)])


def test_not_toml_and_missing_file(tmp_path):
    bad = _write(tmp_path, "name = [")
    with pytest.raises(RobotFileError, match=r"robot file .*robot.toml: invalid TOML"):
        load_robot(bad)
    with pytest.raises(RobotFileError, match="cannot read"):
        load_robot(tmp_path / "nope.toml")


def test_controlled_coordinates_count_must_equal_cables():
    doc = _doc()
    doc["controlled_coordinates"] = ["x", "y", "z"]
    with pytest.raises(RobotFileError, match="controls n coordinates"):
        robot_from_dict(doc, "mem.toml")


def test_robot_arrays_are_read_only(robot):
    with pytest.raises(ValueError):
        robot.entry_points_m[0, 0] = 1.0
