"""The per-sample fault gate's re-solves on rows with statics rows (issue 19's fault matrix,
spikes_sigma2 dk): a reading the gate drops is solved as if it were missing.

Set B stops a re-solve at the first iterate whose residuals are inside their thresholds (ITC 5).
Started from the solution the spiked reading pulled, the statics rows' gradient was still large
there and the row stopped short of its minimum (0.89 cm off instead of 0.44 cm); started from the
row's own warm start it is the solve of the row without that reading
(:data:`cablepose.solvers.dk.GATE_FROM_ROW_START`)."""

import numpy as np
import pytest

import cablepose
from cablepose.io.logs import log_frame, write_log
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory
from cablepose.solvers import dk

ROW = 218  # the fault matrix's worst spikes_sigma2 dk row, on the first 400 rows of its log
POSE = ["x", "y", "z", "roll", "pitch", "yaw"]


@pytest.fixture(scope="module")
def logs(robot, tmp_path_factory):
    """The fault matrix's log (eq. 18 path at the paper's 20.24 Hz, realistic errors, seed 1), first
    400 rows: clean, with a 30 deg spike on sigma2 at ROW, and with that reading missing. The truth
    is the commanded equilibrium (``slack=False``: cable 4 pushing up to 2.5 N on these rows), the
    log ROW was found on; the simulator's default lets that cable hang slack since."""
    full = paper_trajectory(rate_hz=73891 / 3650.0)
    traj = Trajectory(full.t[:400], full.controlled[:400], full.description)
    sim = simulate(robot, traj, load_errors(robot, "realistic"), seed=1, slack=False)
    j = robot.channel_names.index("sigma2")
    d = tmp_path_factory.mktemp("gate_restart")
    paths = {}
    for tag in ("clean", "spike", "missing"):
        Z = sim.measurements.copy()
        if tag == "spike":
            Z[ROW, j] += np.deg2rad(30.0)
        elif tag == "missing":
            Z[ROW, j] = np.nan
        paths[tag] = d / f"{tag}.parquet"
        write_log(paths[tag], log_frame(robot, sim.t, Z, sim.tensions_n, sim.truth))
    return paths, sim.truth


def _dk(path, **options):
    return cablepose.estimate(path, mode="dk", sensors="sli", **options)


def test_a_dropped_reading_is_solved_as_a_missing_one(logs):
    paths, truth = logs
    spiked, missing, clean = _dk(paths["spike"]), _dk(paths["missing"]), _dk(paths["clean"])
    assert "dropped:sigma2" in spiked["flags"][ROW].split(";")
    assert spiked["status"][ROW].startswith("itc")
    # the same solve as the row whose reading is missing (same start, same readings, same statics rows)
    np.testing.assert_allclose(spiked[POSE].to_numpy()[ROW], missing[POSE].to_numpy()[ROW], rtol=0, atol=1e-12)
    # and the clean row's pose to well inside its std (0.2 cm): the spike's pull is gone
    # (from the pulled pose the row stopped 0.45 cm from it, 0.89 cm from the truth)
    gap = np.linalg.norm(spiked[POSE[:3]].to_numpy()[ROW] - clean[POSE[:3]].to_numpy()[ROW])
    std = np.linalg.norm(clean[["std_x", "std_y", "std_z"]].to_numpy()[ROW])
    assert gap < 0.05 * std
    err = np.linalg.norm(spiked[POSE[:3]].to_numpy()[ROW] - truth[ROW, :3])
    err_clean = np.linalg.norm(clean[POSE[:3]].to_numpy()[ROW] - truth[ROW, :3])
    assert err < err_clean + 1e-4


def test_rows_the_gate_does_not_touch_are_unchanged(logs, monkeypatch):
    """Only the re-solves' start changes: every row before the first one the gate re-solves is
    bitwise the same as with the solution as the start, later rows differ only through their warm
    start (the row right after a re-solved one below 0.1 mm, the others below 0.01 mm), the
    statuses and flags are the same, and without statics rows nothing changes at all."""
    paths, _ = logs
    new = _dk(paths["spike"])
    new_plain = _dk(paths["spike"], statics="off")
    monkeypatch.setattr(dk, "GATE_FROM_ROW_START", False)
    old = _dk(paths["spike"])
    old_plain = _dk(paths["spike"], statics="off")
    gated = np.flatnonzero([("dropped:" in f or "inconsistent" in f) for f in old["flags"].fillna("")])
    assert ROW in gated
    first = int(gated[0])
    X, Y = new[POSE].to_numpy(), old[POSE].to_numpy()
    np.testing.assert_array_equal(X[:first], Y[:first])
    assert not np.array_equal(X[ROW], Y[ROW])
    after = np.setdiff1d(gated + 1, gated)  # warm-started from a re-solved row
    rest = np.setdiff1d(np.arange(first, len(X)), np.r_[gated, after])
    assert np.nanmax(np.abs(X[after, :3] - Y[after, :3])) < 1e-4
    assert np.nanmax(np.abs(X[rest, :3] - Y[rest, :3])) < 1e-5
    assert list(new["flags"]) == list(old["flags"]) and list(new["status"]) == list(old["status"])
    np.testing.assert_array_equal(new_plain[POSE].to_numpy(), old_plain[POSE].to_numpy())
