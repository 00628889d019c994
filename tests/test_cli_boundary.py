"""The CLI boundary: unit mistakes, bad options refused before work, safe output, exit codes."""

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cablepose.cli import main
from cablepose.io.atomic import atomic_path
from cablepose.io.logs import read_log, write_table
from cablepose.io.units import UnitError, parse_units


@pytest.fixture(scope="module")
def sim_csv(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    return simulated_log(d / "run.csv", 120)


def simulated_log(path, n, seed=2, errors="table3_gaussian"):
    """The first ``n`` samples of the eq. 18 path at 100 Hz, simulated and saved."""
    from cablepose.models.robot import load_robot
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import save_simulation, simulate
    from cablepose.sim.trajectories import Trajectory, paper_trajectory

    robot = load_robot()
    full = paper_trajectory(rate_hz=100.0)
    tr = Trajectory(full.t[:n], full.controlled[:n], full.description)
    save_simulation(robot, simulate(robot, tr, load_errors(robot, errors), seed=seed), path)
    return path


def _foreign(sim_csv, tmp_path, **scale):
    """The simulated log with its columns scaled (a unit mistake) and no cablepose metadata."""
    df = pd.read_csv(sim_csv)
    for prefix, f in scale.items():
        cols = {"l": [c for c in df if c[:1] == "l" and c[1:].isdigit()],
                "sigma": [c for c in df if c.startswith("sigma")],
                "att": ["roll", "pitch", "yaw"], "t": ["t"]}[prefix]
        df[cols] = df[cols] * f
    if "t" in scale:
        df["t"] = np.round(df["t"])
    p = tmp_path / "foreign.csv"
    df.to_csv(p, index=False)
    return p


@pytest.mark.parametrize("scale, key, hint", [
    ({"l": 1000.0}, "l1", "looks like millimetres: use --units lengths=mm"),
    ({"l": 100.0}, "l1", "looks like centimetres: use --units lengths=cm"),
    ({"sigma": 180 / np.pi}, "sigma", "looks like degrees: use --units swivels=deg"),
    ({"t": 1000.0}, "'t'", "looks like time in ms: use --units time=ms"),
])
def test_each_unit_mistake_gets_its_message_and_units_converts(robot, sim_csv, tmp_path, scale, key, hint, capsys):
    p = _foreign(sim_csv, tmp_path, **scale)
    with pytest.raises(UnitError, match=hint):
        read_log(p, robot)
    out = tmp_path / "e.csv"
    assert main(["estimate", str(p), "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0] and hint in err[0] and not out.exists()
    unit = hint.split("--units ")[1].split()[0]
    ref = read_log(sim_csv, robot)
    conv = read_log(p, robot, units=unit)
    np.testing.assert_allclose(conv.measurements, ref.measurements, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(conv.t, ref.t if "t" not in scale else np.round(ref.t * 1000) / 1000, rtol=1e-12)


def test_attitude_in_degrees_and_isolated_out_of_range_cells(robot, sim_csv, tmp_path):
    df = pd.read_csv(sim_csv)
    df.loc[5, "sigma2"] = 7.0  # one reading outside +-pi: a fault of that sample, not a unit mistake
    df.loc[9, "l3"] = -0.4
    p = tmp_path / "a.csv"
    df.to_csv(p, index=False)
    log = read_log(p, robot)
    assert log.out_of_range[5, robot.channel_names.index("sigma2")] and np.isnan(log.measurements[5, 5])
    assert log.out_of_range.sum() == 2
    assert np.isfinite(log.measurements[6]).all()  # the input frame's other cells untouched
    out = tmp_path / "e.csv"
    assert main(["estimate", str(p), "--quiet", "--out", str(out)]) == 0
    e = pd.read_csv(out, keep_default_na=False)
    assert e.loc[5, "flags"] == "range:sigma2" and e.loc[9, "flags"] == "range:l3" and e.loc[6, "flags"] == ""
    df[["roll", "pitch", "yaw"]] = np.rad2deg(df[["roll", "pitch", "yaw"]]) * 20  # far outside any attitude
    df.to_csv(p, index=False)
    with pytest.raises(UnitError, match=r"column '(roll|pitch|yaw)'.*degrees"):
        read_log(p, robot)


def test_swivels_and_attitude_in_degrees_get_one_combined_fix(robot, sim_csv, tmp_path):
    df = pd.read_csv(sim_csv)
    angles = [c for c in df if c.startswith("sigma")] + ["roll", "pitch", "yaw"]
    df[angles] = np.rad2deg(df[angles])
    p = tmp_path / "deg.csv"
    df.to_csv(p, index=False)
    with pytest.raises(UnitError, match=r"use --units angles=deg \(") as exc:
        read_log(p, robot)
    assert "sigma1" in str(exc.value) and "roll" in str(exc.value)  # every failing channel named at once
    conv = read_log(p, robot, units="angles=deg")
    np.testing.assert_allclose(conv.measurements, read_log(sim_csv, robot).measurements, rtol=1e-12, atol=1e-12)
    df[[c for c in df if c[:1] == "l" and c[1:].isdigit()]] *= 1000  # and lengths in mm: one fix for all
    df.to_csv(p, index=False)
    with pytest.raises(UnitError, match=r"use --units lengths=mm,angles=deg \("):
        read_log(p, robot)


def test_parse_units():
    u = parse_units("lengths=mm, angles=deg,time=ms")
    assert (u.lengths, u.swivels, u.attitude, u.time) == ("mm", "deg", "deg", "ms")
    assert u.factor("lengths") == 1e-3 and u.factor("time") == 1e-3
    for bad, msg in [("lengths=ft", "unknown unit 'ft'"), ("speed=m", "unknown key 'speed'"), ("mm", "KEY=UNIT")]:
        with pytest.raises(ValueError, match=msg):
            parse_units(bad)


@pytest.mark.parametrize("argv, msg", [
    (["--k-sigma", "inf"], "--k-sigma"),
    (["--k-sigma", "-1"], "--k-sigma"),
    (["--initial-xyz-m", "nan", "0", "0"], "--initial-xyz-m"),
    (["--guess-stride", "0"], "--guess-stride"),
    (["--max-iterations", "0"], "--max-iterations"),
    (["--max-condition", "1"], "--max-condition"),
    (["--lag", "0"], "--lag"),
    (["--prior-speed", "nan"], "--prior-speed"),
    (["--step-tol", "-1e-3"], "--step-tol"),
    (["--jobs", "0"], "--jobs"),
    (["--units", "lengths=feet"], "unknown unit"),
    (["--sensors", "slx"], "--sensors"),
    (["--mode", "fast"], "--mode"),
])
def test_bad_options_refused_before_work(sim_csv, tmp_path, monkeypatch, capsys, argv, msg):
    def boom(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr("cablepose.pipeline.estimate_file", boom)
    monkeypatch.setattr("cablepose.io.logs.read_log", boom)
    out = tmp_path / "e.csv"
    assert main(["estimate", str(sim_csv), "--quiet", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
    assert not out.exists()


def test_out_paths_checked_before_reading_the_log(sim_csv, tmp_path, monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("log read")

    monkeypatch.setattr("cablepose.io.logs.read_log", boom)
    (tmp_path / "dir.csv").mkdir()
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    cases = [(tmp_path / "e.txt", "unknown file type"), (tmp_path / "missing" / "e.csv", "does not exist"),
             (tmp_path / "dir.csv", "is a folder"), (tmp_path, "is a folder"), (sim_csv, "is the input file")]
    if os.geteuid() != 0:  # root can write anywhere
        cases.append((ro / "e.csv", "not writable"))
    for out, msg in cases:
        assert main(["estimate", str(sim_csv), "--quiet", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (out, err)
    assert main(["estimate", str(sim_csv), str(sim_csv), "--out", str(tmp_path / "e.csv")]) == 2
    assert "use --out-dir" in capsys.readouterr().err


def test_bad_logs_one_line_exit_2(robot, tmp_path, capsys):
    empty = tmp_path / "empty.csv"
    empty.write_text("t,l1,l2,l3,l4,roll,pitch,yaw\n")
    for log, msg in [(empty, "no samples (0 rows)"), (tmp_path, "is a folder"), (tmp_path / "nope.csv", "no such file")]:
        for mode in ("dk", "smooth"):
            assert main(["estimate", str(log), "--sensors", "li", "--mode", mode, "--out", str(tmp_path / "e.csv")]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and msg in err[0], err


def test_nothing_solved_exits_3_and_few_solved_warns(sim_csv, tmp_path, capsys):
    df = pd.read_csv(sim_csv)
    df[["sigma1", "sigma2", "sigma3", "sigma4", "roll", "pitch", "yaw"]] = np.nan  # lengths only: 4 < 6 residuals
    p = tmp_path / "l.csv"
    df.to_csv(p, index=False)
    out = tmp_path / "e.csv"
    assert main(["estimate", str(p), "--quiet", "--sensors", "l", "--out", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no row has a pose" in err[0] and "too_few_measurements 120" in err[0]
    assert len(pd.read_csv(out)) == 120  # the table is still written: it says why
    df = pd.read_csv(sim_csv)
    df.loc[:79, ["l1", "l2", "l3", "l4"]] = np.nan  # 80 of 120 rows without lengths
    df.to_csv(p, index=False)
    assert main(["estimate", str(p), "--quiet", "--sensors", "li", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    import re

    m = re.search(r"warning: .*l.csv: only (\d+) of 120 rows solved", err)
    assert m and 30 <= int(m.group(1)) <= 40, err


def test_internal_errors_and_interrupts(sim_csv, tmp_path, monkeypatch, capsys):
    def indeterminate(*a, **k):
        raise RuntimeError("\nIndeterminate linear system detected while working near variable 8 (Symbol: x8).\n\n"
                           "Thrown when a linear system is ill-posed.")

    monkeypatch.setattr("cablepose.pipeline._solve", indeterminate)
    out = tmp_path / "e.csv"
    assert main(["estimate", str(sim_csv), "--quiet", "--mode", "smooth", "--out", str(out)]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "indeterminate linear system" in err[0] and "--debug" in err[0]
    assert main(["estimate", str(sim_csv), "--quiet", "--mode", "smooth", "--out", str(out), "--debug"]) == 4
    assert "Traceback" in capsys.readouterr().err

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr("cablepose.pipeline._solve", interrupt)
    assert main(["estimate", str(sim_csv), "--quiet", "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip() == "cablepose: interrupted"
    assert not out.exists()


def test_failed_write_leaves_the_old_file_intact(tmp_path, monkeypatch):
    old = pd.DataFrame({"t": [0.0, 1.0], "x": [1.0, 2.0]})
    for suffix in (".csv", ".parquet"):
        p = write_table(old, tmp_path / f"e{suffix}", metadata={"v": 1})
        before = p.read_bytes()
        new = pd.DataFrame({"t": np.arange(1000.0), "x": np.arange(1000.0)})

        def failing(self, *a, **k):
            path = a[0] if a else k.get("path_or_buf") or k.get("path")
            with open(path, "w") as fh:
                fh.write("t,x\n0,")  # a partial write, then the process "dies"
            raise OSError("disk full")

        with monkeypatch.context() as m:
            m.setattr(pd.DataFrame, "to_csv", failing)
            import pyarrow.parquet as pq

            m.setattr(pq, "write_table", lambda table, where, **k: failing(None, where))
            with pytest.raises(OSError, match="disk full"):
                write_table(new, p)
        assert p.read_bytes() == before
        assert sorted(q.name for q in tmp_path.iterdir() if q.name.startswith(".")) == []  # no temporary left


def test_kill_during_write_leaves_the_old_file_intact(tmp_path):
    p = tmp_path / "e.csv"
    p.write_text("t,x\n0,1\n")
    code = (
        "import sys, time\n"
        "from cablepose.io.atomic import atomic_path\n"
        f"with atomic_path({str(p)!r}) as tmp:\n"
        "    fh = open(tmp, 'w'); fh.write('t,x\\n' + '0,1\\n' * 100000); fh.flush()\n"
        "    print('writing', flush=True); time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert p.read_text() == "t,x\n0,1\n"
    with atomic_path(p) as tmp:  # a completed write replaces it
        tmp.write_text("t,x\n5,6\n")
    assert p.read_text() == "t,x\n5,6\n"
