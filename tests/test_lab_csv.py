"""Lab CSVs: separators, extra text columns, ISO / named-unit time columns, ambiguous times,
NUL bytes, huge header fields and infinite cells. Each works or is refused in one line (exit 2)."""

import numpy as np
import pandas as pd
import pytest

from cablepose.cli import main
from cablepose.errors import LogFormatError
from cablepose.io.logs import log_frame, read_log
from cablepose.io.units import UnitError
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import paper_trajectory


@pytest.fixture(scope="module")
def frame(robot):
    from dataclasses import replace

    tr = paper_trajectory(rate_hz=100.0)
    tr = replace(tr, t=tr.t[:300], controlled=tr.controlled[:300])
    sim = simulate(robot, tr, None, seed=1)
    return log_frame(robot, sim.t, sim.measurements)


def _ref(robot, frame, tmp_path):
    p = tmp_path / "ref.csv"
    frame.to_csv(p, index=False)
    return read_log(p, robot)


def test_semicolons_are_detected_with_decimal_commas(robot, frame, tmp_path):
    ref = _ref(robot, frame, tmp_path)
    p = tmp_path / "semi.csv"
    frame.to_csv(p, index=False, sep=";")
    np.testing.assert_array_equal(read_log(p, robot).measurements, ref.measurements)
    frame.to_csv(p, index=False, sep=";", decimal=",")
    np.testing.assert_allclose(read_log(p, robot).measurements, ref.measurements, rtol=1e-15)


def test_extra_text_columns_are_ignored_with_a_note_naming_them(robot, frame, tmp_path, capsys):
    f = frame.copy()
    f.insert(3, "note", ["calm", "swing, big"] * (len(f) // 2))
    f["operator"] = "ada"
    p = tmp_path / "notes.csv"
    f.to_csv(p, index=False)
    log = read_log(p, robot)
    np.testing.assert_array_equal(log.measurements, _ref(robot, frame, tmp_path).measurements)
    assert len(log.notes) == 1 and "'note'" in log.notes[0] and "'operator'" in log.notes[0]
    rc = main(["estimate", str(p), "--mode", "batch", "--out", str(tmp_path / "e.parquet"), "--quiet"])
    assert rc == 0 and "ignored column(s) 'note', 'operator'" in capsys.readouterr().err


def test_iso_timestamps_and_named_time_units(robot, frame, tmp_path):
    ref = _ref(robot, frame, tmp_path)
    f = frame.copy()
    start = pd.Timestamp("2026-12-23T10:00:00")
    f["t"] = [(start + pd.Timedelta(seconds=float(x))).isoformat() for x in frame["t"]]
    p = tmp_path / "iso.csv"
    f.to_csv(p, index=False)
    np.testing.assert_allclose(read_log(p, robot).t, ref.t, atol=1e-9)
    for name in ("t_ms", "t [ms]", "time (ms)"):
        f = frame.rename(columns={"t": name})
        f[name] = frame["t"] * 1e3 + 5000.5
        f.to_csv(p, index=False)
        np.testing.assert_allclose(read_log(p, robot).t, ref.t + 5.0005, rtol=1e-12)


def test_fractional_milliseconds_are_refused_with_the_unit(robot, frame, tmp_path):
    f = frame.copy()
    f["t"] = 10.5 + 0.5 * np.arange(len(f))  # a 2 kHz log in ms, read as seconds
    p = tmp_path / "ms.csv"
    f.to_csv(p, index=False)
    with pytest.raises(UnitError, match="--units time=ms"):
        read_log(p, robot)
    assert read_log(p, robot, units="time=ms").t[1] == pytest.approx(0.011)
    assert read_log(p, robot, units="time=s").t[1] == 11.0


def test_nul_bytes_and_a_huge_header_field_are_refused_in_one_line(robot, tmp_path, capsys):
    p = tmp_path / "nul.csv"
    p.write_bytes(b"\x00" * 4096)
    with pytest.raises(LogFormatError, match="NUL bytes"):
        read_log(p, robot)
    q = tmp_path / "huge.csv"
    q.write_text("t," + "x" * 200_000 + "\n0,1\n")
    with pytest.raises(LogFormatError, match="line 1: the header line is longer than 128 KiB"):
        read_log(q, robot)
    r = tmp_path / "long.csv"
    r.write_text("t,l1," + "y" * 5000 + "\n0,1,2\n")
    with pytest.raises(LogFormatError, match="a column name of 5000 characters"):
        read_log(r, robot)
    for bad in (p, q):
        rc = main(["estimate", str(bad), "--out", str(tmp_path / "e.parquet"), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1


def test_an_inf_cell_loses_only_its_channel(robot, frame, tmp_path):
    f = frame.copy()
    f.loc[10, "l2"] = np.inf
    f.loc[20, "sigma1"] = -np.inf
    p = tmp_path / "inf.csv"
    f.to_csv(p, index=False)
    log = read_log(p, robot)
    ref = _ref(robot, frame, tmp_path)
    assert np.isnan(log.measurements[10, 1]) and np.isnan(log.measurements[20, 4])
    assert log.out_of_range[10, 1] and log.out_of_range[20, 4] and log.out_of_range.sum() == 2
    keep = np.ones(log.measurements.shape, dtype=bool)
    keep[10, 1] = keep[20, 4] = False
    np.testing.assert_array_equal(log.measurements[keep], ref.measurements[keep])
    from cablepose.api import estimate

    est = estimate(p, mode="batch")
    assert est.status.iloc[10] != "" and "range:l2" in est["flags"].iloc[10]
    assert np.isfinite(est[["x", "y", "z"]].iloc[[10, 20]].to_numpy()).all()


def test_a_bad_number_is_named_by_line_and_column(robot, frame, tmp_path):
    f = frame.astype(object).copy()
    f.loc[7, "l3"] = "1.2.3"
    p = tmp_path / "bad.csv"
    f.to_csv(p, index=False)
    with pytest.raises(LogFormatError, match=r"line 9, column 'l3': cannot read '1.2.3' as a number"):
        read_log(p, robot)


def test_unknown_log_format_keys_say_did_you_mean(tmp_path):
    from cablepose.io.formats import load_log_format

    p = tmp_path / "fmt.toml"
    p.write_text('[time]\ncolumn = "t"\n[lenghts]\ncolumns = ["a", "b", "c", "d"]\n')
    with pytest.raises(LogFormatError, match="unknown field 'lenghts'; did you mean 'lengths'"):
        load_log_format(p)
    p.write_text('[time]\ncolum = "t"\n')
    with pytest.raises(LogFormatError, match="did you mean 'column'"):
        load_log_format(p)


def test_a_slow_log_in_fractional_milliseconds_is_refused_with_the_unit(robot, frame, tmp_path):
    f = frame.copy()
    f["t"] = 1000.0 * np.arange(len(f)) / 20.24  # a 20.24 Hz log in ms: steps of 49.4 "s" read as seconds
    p = tmp_path / "ms20.csv"
    f.to_csv(p, index=False)
    with pytest.raises(UnitError, match="looks like time in ms: use --units time=ms"):
        read_log(p, robot)
    assert read_log(p, robot, units="time=ms").t[1] == pytest.approx(1 / 20.24)
    assert read_log(p, robot, units="time=s").t[1] == pytest.approx(1000 / 20.24)
