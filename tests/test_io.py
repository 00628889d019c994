"""Logs and estimate tables: round trips and errors that name the line and column."""

import numpy as np
import pandas as pd
import pytest

from cablepose.io.logs import LogFormatError, log_frame, read_log, read_table, require_sensors, write_table


def _frame(robot, N=5, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(N) * 0.01
    Z = np.concatenate([rng.uniform(1.0, 2.0, (N, 4)), rng.normal(scale=0.3, size=(N, 7))], axis=1)  # m, rad
    gt = np.concatenate([rng.normal(scale=0.2, size=(N, 3)) + [0, 0, 0.8], rng.normal(scale=0.1, size=(N, 3))], axis=1)
    return log_frame(robot, t, Z, tensions_n=rng.uniform(10, 50, (N, 4)), ground_truth=gt), Z


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_with_metadata(robot, tmp_path, suffix):
    frame, Z = _frame(robot)
    Z[2, 5] = np.nan
    frame.loc[2, "sigma2"] = np.nan
    path = write_table(frame, tmp_path / f"log{suffix}", metadata={"seed": 7})
    log = read_log(path, robot)
    np.testing.assert_array_equal(log.measurements, Z)
    assert log.present.all() and log.tensions_n.shape == (5, 4) and log.ground_truth.shape == (5, 6)
    assert log.metadata == {"seed": 7} and len(log) == 5


def test_absent_columns_are_unavailable_sensors(robot, tmp_path):
    frame, _ = _frame(robot)
    frame = frame.drop(columns=["sigma1", "sigma2", "sigma3", "sigma4", "yaw"])
    path = write_table(frame, tmp_path / "log.csv")
    log = read_log(path, robot)
    assert not log.present[4:8].any() and not log.present[10]
    assert np.isnan(log.measurements[:, 4:8]).all()
    require_sensors(log, robot, "li")  # roll and pitch suffice for an inclinometer
    with pytest.raises(LogFormatError, match=r"needs columns sigma1, sigma2, sigma3, sigma4; missing: sigma1"):
        require_sensors(log, robot, "sli")


def test_bad_cell_names_line_and_column(robot, tmp_path):
    frame, _ = _frame(robot)
    path = tmp_path / "log.csv"
    write_table(frame, path)
    lines = path.read_text().splitlines()
    cells = lines[3].split(",")
    cells[list(frame.columns).index("l2")] = "12,5".replace(",", ";")
    lines[3] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogFormatError, match=r"log.csv: line 4, column 'l2': cannot read '12;5' as a number"):
        read_log(path, robot)


def test_empty_cell_is_a_missing_measurement(robot, tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("t,l1,l2,l3,l4,roll,pitch,yaw\n0,1,1,1,1,0,0,0\n0.01,1,,1,1,0,0,NaN\n")
    log = read_log(path, robot)
    assert np.isnan(log.measurements[1, 1]) and np.isnan(log.measurements[1, 10])
    assert log.measurements[0, 1] == 1.0


def test_time_must_be_present_and_strictly_increasing(robot, tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("l1,l2\n1,2\n")
    with pytest.raises(LogFormatError, match="missing column 't'"):
        read_log(p, robot)
    p.write_text("t,l1\n0,1\n0.1,1\n0.1,1\n0.3,1\n")
    with pytest.raises(LogFormatError, match=r"line 4, column 't': time 0.1 is not greater"):
        read_log(p, robot)
    p.write_text("t,l1\n0,1\n,1\n")
    with pytest.raises(LogFormatError, match=r"line 3, column 't': time is missing"):
        read_log(p, robot)


def test_parquet_errors_name_the_row(robot, tmp_path):
    frame = pd.DataFrame({"t": [0.0, 0.1, 0.05], "l1": [1.0, 1.0, 1.0]})
    p = tmp_path / "a.parquet"
    write_table(frame, p)
    with pytest.raises(LogFormatError, match=r"row 3, column 't'"):
        read_log(p, robot)
    frame = pd.DataFrame({"t": [0.0, 0.1], "l1": ["1.0", "x"]})
    write_table(frame, p)
    with pytest.raises(LogFormatError, match=r"row 2, column 'l1': cannot read 'x'"):
        read_log(p, robot)


def test_other_file_errors(robot, tmp_path):
    with pytest.raises(LogFormatError, match="no such file"):
        read_log(tmp_path / "missing.csv", robot)
    (tmp_path / "a.txt").write_text("t\n0\n")
    with pytest.raises(LogFormatError, match="unknown file type"):
        read_log(tmp_path / "a.txt", robot)
    (tmp_path / "b.csv").write_text("t,l5\n0,1\n")
    with pytest.raises(LogFormatError, match="column 'l5' does not exist for a 4-cable robot"):
        read_log(tmp_path / "b.csv", robot)
    (tmp_path / "c.csv").write_text("t,l1,l1\n0,1,1\n")
    with pytest.raises(LogFormatError, match="duplicate column"):
        read_log(tmp_path / "c.csv", robot)
    (tmp_path / "d.csv").write_text("")
    with pytest.raises(LogFormatError, match="empty file"):
        read_log(tmp_path / "d.csv", robot)


def test_read_table_round_trip(tmp_path):
    df = pd.DataFrame({"t": [0.0, 1.0], "status": ["itc5_residuals", "rank_deficient"], "x": [0.1, np.nan]})
    for suffix in (".csv", ".parquet"):
        back = read_table(write_table(df, tmp_path / f"e{suffix}"))
        pd.testing.assert_frame_equal(back, df)
