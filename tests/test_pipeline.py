"""The one estimation pipeline: CLI and API give identical tables in every mode, final
statuses (solved, imprecise), exit codes that tell the truth, outputs never over inputs."""

from __future__ import annotations

import json
import sys

import numpy as np
import pandas as pd
import pytest

import cablepose
from cablepose.cli import main
from cablepose.config import Config
from cablepose.io.logs import read_table


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from test_cli_boundary import simulated_log

    d = tmp_path_factory.mktemp("pipe")
    return {"gauss": simulated_log(d / "gauss.parquet", 150),
            "realistic": simulated_log(d / "realistic.csv", 150, errors="realistic", seed=4)}


@pytest.mark.parametrize("mode", ["dk", "batch", "window", "smooth"])
def test_cli_and_api_give_identical_tables_in_every_mode(logs, tmp_path, mode):
    out = tmp_path / f"{mode}.parquet"
    assert main(["estimate", str(logs["realistic"]), "--mode", mode, "--sensors", "li", "--quiet",
                 "--out", str(out)]) == 0
    cli = pd.read_parquet(out)
    api = cablepose.estimate(logs["realistic"], mode=mode, sensors="li")
    pd.testing.assert_frame_equal(api, cli)
    assert (api["mode"] == mode).all() and api["solved"].dtype == bool
    assert list(api.columns[7:10]) == ["status", "solved", "iterations"]


def test_sl_with_default_options_exits_0_prints_errors_and_keeps_its_honest_std(logs, tmp_path, capsys):
    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot

    robot = load_robot()
    for name in ("gauss", "realistic"):
        out = tmp_path / f"sl_{name}.parquet"
        assert main(["estimate", str(logs[name]), "--sensors", "sl", "--quiet", "--out", str(out)]) == 0
        cap = capsys.readouterr()
        assert "errors vs ground truth over" in cap.out and "imprecise" in cap.err
        est = pd.read_parquet(out)
        truth = read_log(logs[name], robot).ground_truth
        solved = est["solved"].to_numpy()
        assert solved.mean() > 0.9
        # honest std: the errors of the solved rows are inside 3 std on (nearly) every row and axis
        X = est[["x", "y", "z"]].to_numpy()[solved]
        S = est[["std_x", "std_y", "std_z"]].to_numpy()[solved]
        assert np.isfinite(S).all() and (np.linalg.norm(S, axis=1) > 0.01).all()  # sl: cm-level std, not hidden
        inside = (np.abs(X - truth[solved, :3]) <= 3 * S).all(axis=1)
        assert inside.mean() > 0.9, inside.mean()


def test_exit_3_only_when_no_row_has_a_pose_and_evaluate_export_agree(logs, tmp_path, capsys):
    df = pd.read_parquet(logs["gauss"])
    df[["sigma1", "sigma2", "sigma3", "sigma4", "roll", "pitch", "yaw"]] = np.nan  # 4 lengths < 6 unknowns
    bad = tmp_path / "lengths_only.parquet"
    df.to_parquet(bad)
    est = tmp_path / "none.csv"
    assert main(["estimate", str(bad), "--sensors", "l", "--quiet", "--out", str(est)]) == 3
    assert len(read_table(est)) == len(df)  # the table is written: it says why
    assert main(["evaluate", str(est)]) == 3
    assert main(["export", str(est), "--format", "tum", "--out", str(tmp_path / "none.tum")]) == 3
    sl = tmp_path / "sl.csv"
    assert main(["estimate", str(logs["gauss"]), "--sensors", "sl", "--quiet", "--out", str(sl)]) == 0
    assert main(["evaluate", str(sl)]) == 0
    assert main(["export", str(sl), "--format", "tum", "--out", str(tmp_path / "sl.tum")]) == 0
    assert "evaluated" in capsys.readouterr().out


def test_an_unexpected_exception_is_exit_4_not_bad_input(logs, tmp_path, monkeypatch, capsys):
    def bug(*a, **k):
        raise ValueError("an internal bug, not bad input")

    monkeypatch.setattr("cablepose.pipeline._solve", bug)
    assert main(["estimate", str(logs["gauss"]), "--quiet", "--out", str(tmp_path / "e.csv")]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error, please report" in err[0] and "--debug" in err[0]


def test_config_toml_sections_and_errors_that_name_the_field(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text('mode = "smooth"\n[input]\nsensors = "li"\n[termination]\nk-sigma = 2.5\n[trust]\n'
                 'max_std = [2, 4]\n[window]\nlag = 2\n')
    c = Config.from_toml(p)
    assert (c.mode, c.input.sensors, c.termination.k_sigma, c.trust.max_std, c.window.lag) == \
        ("smooth", "li", 2.5, (2.0, 4.0), 2.0)
    assert c.max_std_m_rad == pytest.approx((0.02, np.deg2rad(4)))
    with pytest.raises(AttributeError):
        c.mode = "dk"  # frozen
    assert Config.from_mapping(c.options()) == Config.from_mapping(c.options())
    assert Config.from_mapping(c.options()).options() == c.options()  # the provenance reads back
    from cablepose.errors import ConfigError

    for text, msg in [("[termination]\nlag = 2\n", "belongs in [window]"),
                      ("[termnation]\nk_sigma = 2\n", "did you mean 'termination'"),
                      ("[trust]\nmax_std = [1]\n", "max_std: expected 2 values"),
                      ("k_sigma = 2\n[termination]\nk-sigma = 3\n", "given twice"),
                      ("sensors = 3\n", "sensors: expected a string"),
                      ("calib-groups = 'lenghts'\n", "unknown group 'lenghts'")]:
        p.write_text(text)
        with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            Config.from_toml(p)
    with pytest.raises(TypeError, match="did you mean 'k_sigma'"):
        Config.from_options(ksigma=3)
    with pytest.raises(ValueError, match="lag"):
        Config.from_options(lag=0)


def test_calibration_group_names_equal_the_calibration_package():
    from cablepose.calibration.params import DEFAULT_GROUPS, GROUPS, parse_groups
    from cablepose.config import CALIBRATION_GROUP_ALIASES, CALIBRATION_GROUPS, DEFAULT_CALIBRATION_GROUPS, \
        calibration_groups

    assert CALIBRATION_GROUPS == tuple(GROUPS)
    assert parse_groups(DEFAULT_CALIBRATION_GROUPS) == tuple(DEFAULT_GROUPS)
    for alias in CALIBRATION_GROUP_ALIASES:
        assert calibration_groups(alias) == ",".join(parse_groups(alias))


@pytest.fixture()
def inputs(logs, tmp_path):
    """Copies of every kind of input file of a run, with their bytes to compare afterwards."""
    from cablepose.models.robot import default_robot_path

    log = tmp_path / "log.csv"
    log.write_bytes(logs["realistic"].read_bytes())
    meta = tmp_path / "log.csv.meta.json"
    src_meta = logs["realistic"].with_name(logs["realistic"].name + ".meta.json")
    meta.write_bytes(src_meta.read_bytes())
    robot = tmp_path / "robot.toml"
    robot.write_bytes(default_robot_path().read_bytes())
    cfg = tmp_path / "run.toml"
    cfg.write_text('quiet = true\n')
    return {"log": log, "meta": meta, "robot": robot, "config": cfg}


def _unchanged(files, before):
    return all(p.read_bytes() == before[k] for k, p in files.items())


def test_no_output_option_writes_over_an_input_and_checks_run_before_work(inputs, tmp_path, monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("work started")

    before = {k: p.read_bytes() for k, p in inputs.items()}
    log, robot, cfg = str(inputs["log"]), str(inputs["robot"]), str(inputs["config"])
    base = ["estimate", log, "--robot", robot, "--config", cfg]
    with monkeypatch.context() as m:
        m.setattr("cablepose.pipeline.run", boom)
        m.setattr("cablepose.pipeline.read_log", boom)
        cases = [
            ([*base, "--out", log], "--out"),
            ([*base, "--out", str(tmp_path / "e.csv"), "--self-calibrate", "--calib-out", robot], "--calib-out"),
            ([*base, "--out", str(tmp_path / "e.csv"), "--self-calibrate", "--calib-out", cfg], "--calib-out"),
            ([*base, "--out", str(tmp_path / "e.csv"), "--calib-out", str(tmp_path / "c.toml")], "--self-calibrate"),
            ([*base, "--out", str(tmp_path / "e.csv"), "--plot", str(tmp_path / "e.csv")], "--plot"),
        ]
        for argv, msg in cases:
            assert main(argv) == 2, argv
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and msg in err[0], (argv, err)
    assert _unchanged(inputs, before)
    # a real estimate, then the commands that read it may not write over it or its provenance
    est = tmp_path / "est.csv"
    assert main([*base, "--out", str(est)]) == 0
    est_meta = tmp_path / "est.csv.meta.json"
    files = dict(inputs, est=est, est_meta=est_meta)
    before = {k: p.read_bytes() for k, p in files.items()}
    for argv, msg in [
        (["evaluate", str(est), "--json-out", str(est_meta)], "--json-out"),
        (["evaluate", str(est), "--json-out", str(inputs["meta"])], "--json-out"),
        (["evaluate", str(est), "--plot", str(tmp_path / "p.png"), "--json-out", str(tmp_path / "p.png")], "--json-out"),
        (["export", str(est), "--format", "csv", "--out", log], "--out"),
        (["export", str(est), "--format", "csv", "--out", str(tmp_path / "t.csv"), "--truth-out", log], "--truth-out"),
    ]:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (argv, err)
    assert _unchanged(files, before)


@pytest.mark.parametrize("text, msg", [("[1, 2, 3]", "must be a JSON object"),
                                       ("[" * 100000 + "]" * 100000, "nested too deeply"),
                                       ("{", "not valid JSON")])
def test_bad_provenance_json_exits_2_naming_the_file(logs, tmp_path, capsys, text, msg):
    est = tmp_path / "est.csv"
    assert main(["estimate", str(logs["gauss"]), "--quiet", "--out", str(est)]) == 0
    capsys.readouterr()
    sidecar = tmp_path / "est.csv.meta.json"
    sidecar.write_text(text)
    for argv in (["info", str(est)], ["evaluate", str(est)], ["export", str(est), "--format", "tum", "--out",
                                                               str(tmp_path / "x.tum")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(sidecar) in err[0] and msg in err[0], err


def test_broken_pipe_ends_quietly(logs, tmp_path, monkeypatch, capsys):
    import io
    import os

    est = tmp_path / "est.csv"
    assert main(["estimate", str(logs["gauss"]), "--quiet", "--out", str(est)]) == 0
    capsys.readouterr()
    fd = os.open(os.devnull, os.O_WRONLY)

    class GoneReader(io.StringIO):  # stdout of `cablepose info EST | head -1` once head has exited
        def write(self, s):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            return fd

    try:
        monkeypatch.setattr(sys, "stdout", GoneReader())
        rc = main(["info", str(est), "--json"])
    finally:
        os.close(fd)
    assert rc == 141
    assert capsys.readouterr().err == ""


def test_provenance_records_the_sectioned_config_and_solved_rows(logs, tmp_path):
    from cablepose.io.provenance import read_provenance

    est = tmp_path / "e.parquet"
    assert main(["estimate", str(logs["gauss"]), "--quiet", "--k-sigma", "2.5", "--out", str(est)]) == 0
    meta = read_provenance(est)
    assert meta["config"]["k_sigma"] == 2.5 and meta["solved_rows"] == int(pd.read_parquet(est)["solved"].sum())
    again = Config.from_mapping({k: v for k, v in meta["config"].items()})
    assert again.termination.k_sigma == 2.5
    json.dumps(meta)  # JSON-able


def test_only_the_smoother_modes_load_the_calibration_package(logs):
    """The default self-calibration is a rule of the smoothers (``smooth``, ``window``): a dk or
    batch run without calibration options never imports :mod:`cablepose.calibration` (its import
    was about 50 ms of every dk run), and a window run still asks the rule."""
    import subprocess

    code = ("import sys\nimport cablepose\n"
            "for mode in ('dk', 'batch', 'window'):\n"
            f"    cablepose.estimate({str(logs['gauss'])!r}, mode=mode, sensors='sli')\n"
            "    print(mode, 'cablepose.calibration' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["dk", "False", "batch", "False", "window", "True"], out[-300:]
