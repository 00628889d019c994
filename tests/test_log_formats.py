"""Log formats: a foreign lab layout (mm, degrees, ms, encoder counts, signs, home values, AHRS
mounting rotation) read into the same SI log; the shipped IRMA layout."""

import numpy as np
import pandas as pd
import pytest

from cablepose.cli import main
from cablepose.io.formats import load_log_format, log_format_from_dict
from cablepose.io.logs import LogFormatError, read_log
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from test_cli_boundary import simulated_log

    return simulated_log(tmp_path_factory.mktemp("fmt") / "run.csv", 200)


def _irma_layout(df):
    out = pd.DataFrame({"time_ms": df["t"] * 1000})
    for i in range(1, 5):
        out[f"cable{i}_mm"] = df[f"l{i}"] * 1000
        out[f"swivel{i}_deg"] = np.rad2deg(df[f"sigma{i}"])
    for c in ("roll", "pitch", "yaw"):
        out[f"incl_{c}_deg"] = np.rad2deg(df[c])
    out.loc[out.index % 10 != 0, ["incl_roll_deg", "incl_pitch_deg", "incl_yaw_deg"]] = np.nan  # its own rate
    for c, g in zip(("x", "y", "z"), ("gt_x", "gt_y", "gt_z")):
        out[f"vicon_{c}_mm"] = df[g] * 1000
    for c in ("roll", "pitch", "yaw"):
        out[f"vicon_{c}_deg"] = np.rad2deg(df[f"gt_{c}"])
    return out


def test_shipped_irma_layout_reads_a_foreign_log(robot, sim, tmp_path, capsys):
    ref = read_log(sim, robot)
    df = pd.read_csv(sim)
    p = tmp_path / "irma.csv"
    _irma_layout(df).to_csv(p, index=False)
    log = read_log(p, robot, log_format="irma_lab")
    np.testing.assert_allclose(log.t, ref.t, rtol=1e-12)
    np.testing.assert_allclose(log.measurements[:, :8], ref.measurements[:, :8], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(log.measurements[::10, 8:], ref.measurements[::10, 8:], atol=1e-14)
    assert np.isnan(log.measurements[1, 8:]).all()
    np.testing.assert_allclose(log.ground_truth, ref.ground_truth, atol=1e-12)
    out = tmp_path / "e.parquet"
    assert main(["estimate", str(p), "--log-format", "irma_lab", "--quiet", "--out", str(out)]) == 0
    assert "errors vs ground truth" in capsys.readouterr().out
    assert main(["evaluate", str(out)]) == 0  # the truth from the same foreign log, through the recorded format
    assert "absolute pose error" in capsys.readouterr().out
    # without the format: a clear error
    assert main(["estimate", str(p), "--quiet", "--out", str(out)]) == 2
    assert "missing: l1, l2, l3, l4" in capsys.readouterr().err  # time_ms is read as a time in ms; no lengths


def test_encoder_counts_signs_home_values_and_mounting(robot, sim, tmp_path):
    ref = read_log(sim, robot)
    df = pd.read_csv(sim)
    cpr, r, ratio = 4096, 0.05, 10.0
    m_per_count = 2 * np.pi * r / (cpr * ratio)
    home_l, home_counts = 1.5, 1000.0
    foreign = pd.DataFrame({"stamp_us": np.round(df["t"] * 1e6)})
    for i in range(1, 5):  # relative winch encoders, counting down as the cable pays out
        foreign[f"enc{i}"] = home_counts - (df[f"l{i}"] - home_l) / m_per_count
        foreign[f"sw{i}"] = np.rad2deg(df[f"sigma{i}"])
    mount_rpy = np.deg2rad([2.0, -1.0, 90.0])  # the AHRS frame in the platform frame
    R_ahrs = rotation_from_rpy(df[["roll", "pitch", "yaw"]].to_numpy()) @ rotation_from_rpy(mount_rpy[None])[0]
    foreign[["ahrs_r", "ahrs_p", "ahrs_y"]] = np.rad2deg(rpy_from_rotation(R_ahrs))
    p = tmp_path / "lab.csv"
    foreign.to_csv(p, index=False)
    fmt = tmp_path / "lab.toml"
    fmt.write_text(f"""
name = "test lab"
[time]
column = "stamp_us"
unit = "us"
[lengths]
columns = ["enc1", "enc2", "enc3", "enc4"]
unit = "counts"
counts_per_rev = {cpr}
drum_radius_m = {r}
transmission_ratio = {ratio}
sign = -1
home_value = {home_l}
home_reading = {home_counts}
[swivels]
columns = ["sw1", "sw2", "sw3", "sw4"]
unit = "deg"
[attitude]
columns = ["ahrs_r", "ahrs_p", "ahrs_y"]
unit = "deg"
mounting_rpy_deg = [2.0, -1.0, 90.0]
""")
    log = read_log(p, robot, log_format=fmt)
    np.testing.assert_allclose(log.measurements[:, :8], ref.measurements[:, :8], atol=1e-12)
    np.testing.assert_allclose(log.measurements[:, 8:], ref.measurements[:, 8:], atol=1e-12)
    np.testing.assert_allclose(log.t, np.round(ref.t * 1e6) / 1e6, atol=1e-12)
    assert log.ground_truth is None


@pytest.mark.parametrize("doc, msg", [
    ({"lengths": {"columns": ["a"]}}, r"\[time\] table"),
    ({"time": {"column": "t", "unit": "fortnight"}}, "unknown unit 'fortnight'"),
    ({"time": {"column": "t"}, "lengths": {"columns": ["a"], "unit": "counts"}}, "needs counts_per_rev"),
    ({"time": {"column": "t"}, "lengths": {"columns": ["a"], "unit": "counts", "counts_per_rev": 100}},
     "needs drum_radius_m"),
    ({"time": {"column": "t"}, "lengths": {"columns": ["a"], "sign": 2}}, "sign must be 1 or -1"),
    ({"time": {"column": "t"}, "attitude": {"columns": ["r", "p"]}}, "3 names"),
    ({"time": {"column": "t"}, "colour": 1}, "unknown field 'colour'"),
    ({"time": {"column": "t"}, "channels": {"speed": {"column": "v"}}}, "not a channel name"),
])
def test_bad_log_formats_name_the_field(doc, msg):
    with pytest.raises(LogFormatError, match=msg):
        log_format_from_dict(doc, "lab.toml")


def test_missing_mapped_column_and_unknown_shipped_name(robot, sim, tmp_path):
    fmt = log_format_from_dict({"time": {"column": "time_ms", "unit": "ms"}, "lengths": {"columns": ["L1"]}}, "f.toml")
    p = tmp_path / "x.csv"
    p.write_text("time_ms,L2\n0,1\n")
    with pytest.raises(LogFormatError, match=r"column 'L1' \(mapped to 'l1' by f.toml\) not in the log"):
        read_log(p, robot, log_format=fmt)
    with pytest.raises(LogFormatError, match="shipped ones: irma_lab"):
        load_log_format("no_such_lab")
