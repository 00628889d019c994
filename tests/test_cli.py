"""Command line: simulate -> estimate, demo, and clear errors."""

import numpy as np
import pandas as pd

from cablepose.cli import main
from cablepose.io.logs import read_table


def test_simulate_then_estimate_rows_out_equal_rows_in(tmp_path, capsys):
    log = tmp_path / "run.csv"
    png = tmp_path / "run.png"
    assert main(["simulate", "--samples", "400", "--errors", "realistic", "--seed", "1", "--out", str(log), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "simulated 400 samples" in out and "outside 10-200 N" in out and png.exists()
    # knock out a few cells: a missing value and a whole missing row of measurements
    df = pd.read_csv(log)
    df.loc[11, "l2"] = np.nan  # (row 10 has a slack cable 3 in this log: its l3 is dropped too)
    df.loc[20, ["l1", "l2", "l3", "l4", "sigma1", "sigma2", "sigma3", "sigma4", "roll", "pitch", "yaw"]] = np.nan
    df.to_csv(log, index=False)
    est = tmp_path / "est.parquet"
    assert main(["estimate", str(log), "--sensors", "li", "--itc", "B", "--k-sigma", "3", "--quiet", "--out", str(est)]) == 0
    out = capsys.readouterr().out
    assert "errors vs ground truth" in out
    e = read_table(est)
    assert len(e) == 400
    np.testing.assert_array_equal(e["t"].to_numpy(), df["t"].to_numpy())
    assert e.loc[20, "status"] == "too_few_measurements" and np.isnan(e.loc[20, "x"])
    assert e.loc[11, "status"].startswith("itc") and np.isnan(e.loc[11, "r_l2"])
    for col in ("x", "y", "z", "roll", "pitch", "yaw", "status", "iterations", "mode", "std_x", "std_yaw", "r_l1", "condition"):
        assert col in e.columns
    assert (e["mode"] == "dk").all()


def test_estimate_errors_name_file_line_and_column(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,l1,l2,l3,l4,roll,pitch,yaw\n0,1,1,1,1,0,0,0\n0.01,1,oops,1,1,0,0,0\n")
    assert main(["estimate", str(bad), "--sensors", "li", "--out", str(tmp_path / "e.csv")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv: line 3, column 'l2'" in err
    good = tmp_path / "good.csv"
    good.write_text(bad.read_text().replace("oops", "1"))
    assert main(["estimate", str(good), "--sensors", "sli", "--out", str(tmp_path / "e.csv")]) == 2
    assert "missing: sigma1" in capsys.readouterr().err
    assert main(["estimate", str(bad), "--sensors", "li", "--robot", str(tmp_path / "none.toml"), "--out", "x.csv"]) == 2
    assert "none.toml: cannot read: no such file" in capsys.readouterr().err


def test_demo_runs_and_reports_errors(capsys):
    assert main(["demo", "--samples", "300", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "300 samples" in out and "position mean" in out


import pytest


@pytest.mark.parametrize("mode", ["dk", "batch", "window", "smooth"])
def test_every_mode_writes_the_same_table(tmp_path, mode, capsys):
    log = tmp_path / "run.parquet"
    assert main(["simulate", "--samples", "300", "--rate", "100", "--seed", "3", "--out", str(log)]) == 0
    df = pd.read_parquet(log)
    df.loc[50:54, ["l1", "l2", "l3", "l4", "sigma1", "sigma2", "sigma3", "sigma4", "roll", "pitch", "yaw"]] = np.nan
    df.to_parquet(log)
    est = tmp_path / f"{mode}.csv"
    assert main(["estimate", str(log), "--mode", mode, "--quiet", "--out", str(est)]) == 0
    e = read_table(est)
    assert len(e) == 300 and (e["mode"] == mode).all()
    assert list(e.columns[:10]) == ["t", "x", "y", "z", "roll", "pitch", "yaw", "status", "solved", "iterations"]
    assert e["solved"].dtype == bool and (e["flags"] == "").sum() > 0  # empty flags survive the CSV round trip
    has_own = e["status"].isin(["itc5_residuals", "itc4_residual_norm", "itc3_gradient", "itc2_step", "smoothed"])
    assert (e["solved"] == has_own).all()  # Gaussian errors, sli: no imprecise row
    good = e["status"].isin(["itc5_residuals", "itc4_residual_norm", "itc3_gradient", "itc2_step", "smoothed", "bridged"])
    assert good.sum() >= 295
    assert np.isfinite(e.loc[good, ["std_x", "std_y", "std_z", "std_roll", "std_pitch", "std_yaw"]].to_numpy()).all()
    if mode in ("window", "smooth"):
        assert (e.loc[50:54, "status"] == "bridged").all() and np.isfinite(e.loc[50:54, "x"]).all()
    else:
        assert (e.loc[50:54, "status"] == "too_few_measurements").all() and e.loc[50:54, "x"].isna().all()
    assert "errors vs ground truth" in capsys.readouterr().out


def test_parsing_an_estimate_imports_nothing_heavy_and_still_checks_calib_groups():
    """Parsing ``estimate LOG`` converts no default through a heavy import (a string default of
    --calib-groups used to import the calibration package and gtsam on every estimate); a given
    --calib-groups is still checked at parse time."""
    import subprocess
    import sys

    code = ("import sys\nfrom cablepose.cli import build_parser\n"
            "a = build_parser().parse_args(['estimate', 'x.parquet', '--out', 'y.parquet', '--mode', 'batch'])\n"
            "heavy = [m for m in ('numpy', 'pandas', 'gtsam', 'cablepose.calibration') if m in sys.modules]\n"
            "print('HEAVY', heavy, a.calib_groups)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "HEAVY [] None", out[-300:]
    from cablepose.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["estimate", "x.parquet", "--out", "y.parquet", "--calib-groups", "bogus"])
    a = build_parser().parse_args(["estimate", "x.parquet", "--out", "y.parquet", "--calib-groups", "lengths"])
    assert a.calib_groups == "lengths"


def test_help_imports_no_heavy_module():
    """``cablepose --help`` and ``estimate --help`` parse before numpy, pandas or gtsam load."""
    import subprocess
    import sys

    for argv in (["--help"], ["estimate", "--help"], ["evaluate", "--help"]):
        code = ("import sys\nfrom cablepose.cli import main\n"
                f"rc = main({argv!r})\n"
                "heavy = [m for m in ('numpy', 'pandas', 'gtsam', 'matplotlib') if m in sys.modules]\n"
                "print('HEAVY', heavy, rc)")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        assert out.strip().splitlines()[-1] == "HEAVY [] 0", (argv, out[-300:])
