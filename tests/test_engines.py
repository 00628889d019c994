"""--engine compiled|gtsam: every mode gives the same table with either engine (statuses,
flags, solved; numbers to 1e-9 relative where the arithmetic allows), the engine that ran is
printed and recorded in the provenance, and the help says what runs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from cablepose.api import estimate_result
from cablepose.cli import main
from cablepose.config import Config
from cablepose.io.provenance import read_provenance

pytest.importorskip("numba")

POSE = ["x", "y", "z", "roll", "pitch", "yaw"]
STD = ["std_x", "std_y", "std_z", "std_roll", "std_pitch", "std_yaw"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A realistic 100 Hz log, and the same with a spiked length and a frozen swivel."""
    from test_cli_boundary import simulated_log

    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot
    from cablepose.sim import faults

    d = tmp_path_factory.mktemp("engines")
    clean = simulated_log(d / "realistic.csv", 240, errors="realistic", seed=4)
    robot = load_robot()
    log = read_log(clean, robot)
    Z = faults.spikes(robot, log.t, log.measurements, "l1", fraction=0.03, magnitude_m=0.1, seed=2).measurements
    Z = faults.stuck(robot, log.t, Z, "sigma2", 120, 50).measurements
    df = pd.read_csv(clean)
    df[list(robot.channel_names)] = Z
    faulty = d / "faulty.csv"
    df.to_csv(faulty, index=False)
    return {"clean": clean, "faulty": faulty}


def _same_table(a: pd.DataFrame, b: pd.DataFrame, rtol: float, what) -> None:
    assert list(a.columns) == list(b.columns), what
    for col in ("status", "solved", "flags", "message"):
        if col in a:
            assert a[col].fillna("").astype(str).tolist() == b[col].fillna("").astype(str).tolist(), (what, col)
    for col in a.columns:
        if a[col].dtype.kind != "f":
            continue
        x, y = a[col].to_numpy(float), b[col].to_numpy(float)
        assert np.array_equal(np.isfinite(x), np.isfinite(y)), (what, col)
        if col == "grad_norm":
            # the gradient at convergence is round-off of the normal equations (|g| ~ 1e-9 of
            # the whitened Jacobian's scale): compared in absolute terms
            # (a row the termination stopped short of convergence, e.g. ITC 5 one step after the
            # fault gate's re-solve, keeps a large gradient: relative there)
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-8, err_msg=f"{what} {col}")
            continue
        # atol 1e-12: with the statics rows (default auto) the smoother's physics solves add
        # Gauss-Newton rounds whose rounding reaches 4e-13 on values near 0 (residuals of 3e-5 rad,
        # twists of 2.5e-4 rad/s: 1e-8 .. 3e-7 relative; 1e-10 of the smallest channel sigma)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-12, equal_nan=True, err_msg=f"{what} {col}")


@pytest.mark.parametrize("mode", ["dk", "batch", "smooth"])
@pytest.mark.parametrize("which", ["clean", "faulty"])
def test_gtsam_engine_gives_the_compiled_table(logs, mode, which):
    """dk and batch: each Gauss-Newton step the compiled kernel's own or GTSAM's JacobianFactor
    solve; smooth: the compiled chain (block Cholesky of the normal equations) or GTSAM's
    elimination (QR) of the same graph. Measured: poses and residuals within 5e-12 relative, the
    smoother's std within 3e-10 (the marginals of the normal equations against GTSAM's QR:
    eps x the information matrix's condition number), so 1e-9 holds everywhere."""
    out = {e: estimate_result(logs[which], mode=mode, engine=e) for e in ("compiled", "gtsam")}
    a, b = out["compiled"], out["gtsam"]
    assert a.engine.startswith("compiled") and b.engine.startswith("gtsam"), (a.engine, b.engine)
    assert a.frame["solved"].mean() > 0.8  # the comparison is over real solutions
    _same_table(a.frame, b.frame, 1e-9, (mode, which))


@pytest.mark.parametrize("which", ["clean", "faulty"])
def test_window_gtsam_engine_gives_the_compiled_table(logs, which):
    """The window's engines run one fixed-lag smoother (window_chain.FixedLagSchedule: the same
    linearization points, relinearization rule, cycles, wildfire rule and marginalization time);
    the compiled chain kernels or GTSAM (its factors' linearization, eliminateSequential, the
    marginal by eliminatePartialSequential kept as LinearContainerFactors, gtsam.Marginals)
    compute the numbers. Measured: poses within 5e-16, std within 7e-11 relative (the marginals
    of the normal equations against GTSAM's QR), so 1e-9 holds, statuses and flags identical."""
    out = {e: estimate_result(logs[which], mode="window", engine=e) for e in ("compiled", "gtsam")}
    a, b = out["compiled"], out["gtsam"]
    assert a.engine.startswith("compiled") and b.engine.startswith("gtsam (GTSAM's linearization"), (a.engine, b.engine)
    assert a.frame["solved"].mean() > 0.8
    _same_table(a.frame, b.frame, 1e-9, ("window", which))


def test_engine_is_a_config_field_flag_and_keyword(tmp_path):
    assert Config().solver.engine == "compiled"
    assert Config.from_options(engine="gtsam").solver.engine == "gtsam"
    cfg = tmp_path / "run.toml"
    cfg.write_text('mode = "smooth"\n[solver]\nengine = "gtsam"\n')
    c = Config.from_toml(cfg)
    assert c.solver.engine == "gtsam" and c.options()["engine"] == "gtsam"
    from cablepose.errors import ConfigError, OptionError

    with pytest.raises(OptionError, match="engine"):
        Config.from_options(engine="numba")
    cfg.write_text('[trust]\nengine = "gtsam"\n')
    with pytest.raises(ConfigError, match=r"belongs in \[solver\]"):
        Config.from_toml(cfg)


def test_engine_in_use_is_printed_and_in_the_provenance(logs, tmp_path, capsys):
    out = tmp_path / "s.parquet"
    assert main(["estimate", str(logs["clean"]), "--mode", "batch", "--engine", "gtsam", "--quiet",
                 "--out", str(out)]) == 0
    assert "engine: gtsam" in capsys.readouterr().out
    meta = read_provenance(out)
    assert meta["engine"].startswith("gtsam (every row") and meta["config"]["engine"] == "gtsam"
    json.dumps(meta)
    # a robust loss has no compiled dk path: the run says GTSAM ran, not "compiled"
    est = estimate_result(logs["clean"], mode="dk", loss="huber")
    assert est.engine.startswith("gtsam (robust loss huber")


def test_help_says_what_runs(capsys):
    try:
        code = main(["estimate", "--help"])
    except SystemExit as exc:
        code = exc.code
    assert code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "per-sample DK on GTSAM" not in text
    assert "--engine {compiled,gtsam}" in text and "numba" in text
    assert "iSAM2" not in text  # the window's gtsam engine is the compiled one's fixed-lag smoother, on GTSAM


_NO_NUMBA = """
import sys
sys.modules["numba"] = None  # numba is not importable
import numpy as np
from cablepose.io.logs import read_log
from cablepose.models.robot import load_robot
from cablepose.smoothing import chain_kernels
from cablepose.smoothing.window import run_window
assert not chain_kernels.available()
robot = load_robot()
log = read_log(sys.argv[1], robot)
r = run_window(robot, log.t[:150], log.measurements[:150], 1.0)
np.savez(sys.argv[2], X=r.xyz_rpy, C=r.covariance, S=np.array([str(s) for s in r.status]), E=np.array(r.engine))
"""


def test_window_without_numba_runs_the_gtsam_engine_and_gives_the_compiled_answer(logs, tmp_path):
    """Without numba the window's default is the gtsam engine (no numba anywhere on its path); it
    equals the compiled window run with numba, std included (the systematic share's numba-free
    information once took the smallest per-row sigma of each channel: twice the compiled std)."""
    import subprocess
    import sys

    from cablepose.io.logs import read_log
    from cablepose.models.robot import load_robot
    from cablepose.smoothing.window import run_window

    out = tmp_path / "w.npz"
    subprocess.run([sys.executable, "-c", _NO_NUMBA, str(logs["faulty"]), str(out)], check=True, timeout=600)
    got = np.load(out)
    assert str(got["E"]).startswith("gtsam")
    robot = load_robot()
    log = read_log(logs["faulty"], robot)
    ref = run_window(robot, log.t[:150], log.measurements[:150], 1.0)
    assert ref.engine.startswith("chain")
    assert got["S"].tolist() == [str(s) for s in ref.status]
    np.testing.assert_allclose(got["X"], ref.xyz_rpy, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got["C"], ref.covariance, rtol=1e-6, atol=1e-9 * np.nanmax(np.abs(ref.covariance)))
