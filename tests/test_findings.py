"""A channel rejected on most rows is a finding: warning naming it, likely cause, provenance, exit 5."""

from dataclasses import replace

import numpy as np
import pytest

from cablepose.cli import main
from cablepose.io.logs import log_frame, write_log
from cablepose.io.provenance import read_provenance
from cablepose.sim.errors import load_errors, shipped_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import paper_trajectory
from cablepose.solvers.batch import solve_batch
from cablepose.solvers.findings import channel_findings, rejected_from_flags
from cablepose.solvers.termination import set_b


@pytest.fixture(scope="module")
def sim(robot):
    traj = paper_trajectory(rate_hz=100.0)
    traj = replace(traj, t=traj.t[:1500], controlled=traj.controlled[:1500])
    return simulate(robot, traj, load_errors(robot, shipped_errors("realistic")), seed=4)


def _findings(robot, sim, Z):
    tr = solve_batch(robot, Z, set_b(robot, 3.0), t=sim.t)
    return channel_findings(robot, Z, tr.xyz_rpy, rejected_from_flags(robot, tr.flags))


def test_healthy_log_has_no_finding(robot, sim):
    assert _findings(robot, sim, sim.measurements) == []


def test_flipped_swivel_sign_is_found_with_its_cause(robot, sim):
    Z = sim.measurements.copy()
    Z[:, 5] *= -1  # sigma2
    (f,) = _findings(robot, sim, Z)
    assert f.channel == "sigma2" and f.share > 0.9
    assert f.causes[0].startswith("sign:") and "sigma2" in f.message()


def test_offset_of_3_cm_on_one_cable_is_found_as_an_offset(robot, sim):
    Z = sim.measurements.copy()
    Z[:, 1] += 0.03  # l2
    found = _findings(robot, sim, Z)
    assert [f.channel for f in found] == ["l2"]
    assert any(c.startswith("offset: l2 is +3") for c in found[0].causes)


def test_swapped_columns_are_found_as_a_mapping(robot, sim):
    Z = sim.measurements.copy()
    Z[:, [4, 6]] = Z[:, [6, 4]]  # sigma1 and sigma3 swapped (these two differ in sign: a swap looks wrong)
    found = {f.channel: f for f in _findings(robot, sim, Z)}
    assert found, "a swap of two swivel columns must be found"
    assert any("mapping" in c or "sign" in c for f in found.values() for c in f.causes)


def test_unit_mistake_is_named(robot, sim):
    Z = sim.measurements.copy()
    X = sim.truth.copy()
    rej = np.zeros(Z.shape, dtype=bool)
    Z[:, 6] = np.rad2deg(Z[:, 6])  # sigma3 in degrees
    rej[:, 6] = True
    (f,) = channel_findings(robot, Z, X, rej)
    assert f.causes[0].startswith("unit:") and "degrees" in f.causes[0]


@pytest.mark.parametrize("mode", ["batch", "dk"])
def test_cli_warns_names_the_channel_records_it_and_exits_5(robot, sim, tmp_path, capsys, mode):
    Z = sim.measurements.copy()
    Z[:, 5] *= -1
    log = tmp_path / "flipped.parquet"
    write_log(log, log_frame(robot, sim.t, Z))
    out = tmp_path / "est.parquet"
    rc = main(["estimate", str(log), "--mode", mode, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 5
    assert "finding: channel sigma2" in err and "sign" in err
    meta = read_provenance(out)
    assert any("sigma2" in f for f in meta["findings"])
    clean = tmp_path / "clean.parquet"
    write_log(clean, log_frame(robot, sim.t, sim.measurements))
    assert main(["estimate", str(clean), "--mode", mode, "--out", str(tmp_path / "c.parquet"), "--quiet"]) == 0
    assert read_provenance(tmp_path / "c.parquet")["findings"] == []
