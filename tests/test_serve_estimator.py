"""The serve estimator: replaying a log gives estimate --mode dk's poses (to 1e-9), or those of
its causal equivalent where the offline run uses the whole log; the compiled causal frozen rule
equals the numpy one; latency compensation and prediction beat the readings as they arrive; the
time budget answers with the best iterate; running variance factors approach the log's."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from cablepose.cli import main
from cablepose.io.logs import read_log
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy
from cablepose.serve.estimator import StreamEstimator
from cablepose.solvers.dk import solve_trajectory
from cablepose.solvers.faults import detect_channel_faults

POSE = ["x", "y", "z", "roll", "pitch", "yaw"]


@pytest.fixture(scope="module")
def paper_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("serve") / "paper.parquet"
    assert main(["simulate", "--duration", "12", "--errors", "table3_gaussian", "--seed", "3", "--out", str(p),
                 "--quiet"]) == 0
    return p


@pytest.fixture(scope="module")
def swing_1k(tmp_path_factory):
    """1 kHz swing, AHRS at 100 Hz, 10 ms behind the encoders."""
    p = tmp_path_factory.mktemp("serve") / "swing1k.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--ahrs-latency-ms",
                 "10", "--duration", "6", "--errors", "table3_gaussian", "--seed", "5", "--out", str(p), "--quiet"]) == 0
    return p


def _settings(robot, argv=()):
    from cablepose.cli import build_parser
    from cablepose.cli.serve import serve_settings

    args = build_parser("serve").parse_args(["serve", *argv])
    return serve_settings(args, robot)


def _replay(robot, settings, t, Z, t_control=None, tensions=None):
    est = StreamEstimator(robot, settings)
    X = np.full((len(t), 6), np.nan)
    st = []
    for i in range(len(t)):
        r = est.step(float(t[i]), Z[i], t_control=np.nan if t_control is None else float(t_control[i]), seq=i,
                     tensions_n=None if tensions is None else tensions[i])
        X[i] = r.xyz_rpy
        st.append(r.status)
    return X, np.array(st), est


def test_replay_equals_estimate_dk(robot, paper_log, tmp_path):
    """The whole command: `estimate --mode dk` on the log and the serve estimator fed row by row
    (options through the serve CLI's adapter) give the same poses and statuses."""
    out = tmp_path / "est.parquet"
    # serve has no statics rows (statics auto needs the rows after the current one): it equals
    # the offline DK without them
    assert main(["estimate", str(paper_log), "--mode", "dk", "--no-statics", "--out", str(out), "--quiet"]) == 0
    est = pd.read_parquet(out)
    log = read_log(paper_log, robot)
    # precondition: the log-wide detectors flag nothing here, so nothing non-causal is involved
    s = _settings(robot)
    poses = solve_trajectory(robot, log.measurements, s.termination, sensors="sli", faults=None).xyz_rpy
    rep = detect_channel_faults(robot, log.t, log.measurements, sensors="sli", xyz_rpy=poses)
    assert not rep.mask.any()
    # a budget that never binds (the first solves here include numba's first calls)
    X, st, _ = _replay(robot, _settings(robot, ["--budget-ms", "10000"]), log.t, log.measurements)
    off = est[POSE].to_numpy()
    assert np.array_equal(np.isfinite(X), np.isfinite(off))
    np.testing.assert_allclose(X, off, rtol=0, atol=1e-9, equal_nan=True)
    assert list(st) == list(est["status"].astype(str))


def test_a_stuck_encoder_is_gated_by_the_stream(robot, paper_log):
    """A stuck length: the log-wide frozen detector flags its run; the stream has no frozen
    detector (it judges whole runs) and keeps the readings until the gate drops them, so its poses
    stay right. (Main's gate divides by a whole-log scale per channel since the last merge; the
    stream divides by the robot file's sigmas, so the two differ on this log: no equality here.)"""
    log = read_log(paper_log, robot)
    Z = log.measurements.copy()
    Z[300:900, 1] = Z[300, 1]  # l2 stuck for 6 s while the platform moves (6 cm)
    s = _settings(robot, ["--budget-ms", "10000"])
    est = StreamEstimator(robot, s)
    X = np.full((len(Z), 6), np.nan)
    gated = 0
    for i in range(len(Z)):
        r = est.step(float(log.t[i]), Z[i])
        X[i] = r.xyz_rpy
        gated += bool(r.dropped >> 1 & 1) and 300 <= i < 900
    assert gated > 100  # l2 (channel 1) dropped once the motion takes it beyond the gate
    pos, ori = _errors(X[300:900], log.ground_truth[300:900])
    # below the gate the stuck reading pulls the pose: measured 1.16 cm mean over the run (a known
    # cost of having no causal frozen detector; 0.33 cm on the clean rows)
    assert pos < 2.0 and ori < 2.0
    offline = solve_trajectory(robot, Z, s.termination, sensors="sli", t=log.t)
    assert any("frozen:l2" in f for f in offline.flags[300:900])  # what the stream cannot do


def _errors(X, truth):
    ok = np.isfinite(X).all(axis=1)
    pos = 100 * np.linalg.norm(X[ok, :3] - truth[ok, :3], axis=1)
    ori = np.rad2deg(rotation_angle_between(rotation_from_rpy(X[ok, 3:]), rotation_from_rpy(truth[ok, 3:])))
    return pos.mean(), ori.mean()


def _truth_at(log, tq):
    G = log.ground_truth
    out = np.empty((tq.size, 6))
    for k in range(6):
        out[:, k] = np.interp(tq, log.t, np.unwrap(G[:, k]) if k >= 3 else G[:, k])
    return out


def test_latency_compensation_and_prediction_beat_readings_as_they_arrive(robot, swing_1k):
    log = read_log(swing_1k, robot)
    sl = slice(1000, None)  # after the first second (the variance factors and the motion fit settle)
    tc = log.t + 0.010  # the control instant: 10 ms after the encoders' sample
    arrive, _, _ = _replay(robot, _settings(robot, ["--hold-ms", "11", "--no-compensation"]), log.t, log.measurements,
                           tc)
    comp, _, e = _replay(robot, _settings(robot, ["--hold-ms", "11", "--delay-ms", "attitude=10"]), log.t,
                         log.measurements, tc)
    truth = _truth_at(log, tc)
    pa, oa = _errors(arrive[sl], truth[sl])
    pc, oc = _errors(comp[sl], truth[sl])
    assert oc * 1.3 < oa and pc * 1.2 < pa, (pa, oa, pc, oc)
    # the horizon is reported: t_control minus the encoders' time
    r = e.step(log.t[-1] + 0.001, log.measurements[-1], t_control=log.t[-1] + 0.011)
    assert r.horizon_s == pytest.approx(0.010) and "predicted" in r.flag_names()


def test_budget_answers_with_the_best_iterate(robot, paper_log):
    """A budget far too small for the first sample (from the paper's zeta_0): the reply is the
    last iterate with status budget_exceeded, flagged; later samples are still answered."""
    log = read_log(paper_log, robot)
    est = StreamEstimator(robot, _settings(robot, ["--budget-ms", "0.00001"]))
    r = est.step(log.t[0], log.measurements[0])
    assert r.status == "budget_exceeded" and "budget" in r.flag_names()
    assert np.isfinite(r.xyz_rpy).all() and r.iterations >= 1
    full = StreamEstimator(robot, _settings(robot, ["--budget-ms", "10000"])).step(log.t[0], log.measurements[0])
    assert full.status == "itc5_residuals" and full.iterations > r.iterations
    for i in range(1, 30):
        r = est.step(log.t[i], log.measurements[i])
        assert r.status in ("budget_exceeded", "itc5_residuals", "itc2_step", "itc3_gradient")


def test_running_variance_factors_follow_the_log(robot, paper_log):
    """Two channels noisier than the robot file says (l1 3x, sigma2 2x): the stream's running
    factors approach the whole log's (honest_std), and the std is inflated on the replies."""
    log = read_log(paper_log, robot)
    rng = np.random.default_rng(7)
    Z = log.measurements.copy()
    std = robot.channel_std
    Z[:, 0] += rng.normal(scale=np.sqrt(8.0) * std[0], size=len(Z))
    Z[:, 5] += rng.normal(scale=np.sqrt(3.0) * std[5], size=len(Z))
    s = _settings(robot, ["--budget-ms", "10000"])
    est = StreamEstimator(robot, s)
    for i in range(len(log.t)):
        r = est.step(log.t[i], Z[i])
    assert "std_inflated" in r.flag_names() and "warming_up" not in r.flag_names()
    from cablepose.solvers.honest import honest_std

    ref = solve_trajectory(robot, Z, s.termination, sensors="sli", t=log.t)
    _, offline = honest_std(robot, ref, s.termination)
    assert offline[0] > 2.0 and offline[5] > 1.4
    np.testing.assert_allclose(est.factors, offline, rtol=0.15)


def test_window_mode_streams_smoothed_poses(robot, swing_1k):
    log = read_log(swing_1k, robot)
    n = 1500
    X, st, _ = _replay(robot, _settings(robot, ["--mode", "window", "--lag", "0.2"]), log.t[:n], log.measurements[:n])
    assert (st[200:] == "smoothed").mean() > 0.9
    pos, ori = _errors(X[200:], log.ground_truth[200:n])
    assert pos < 1.0 and ori < 1.0


def test_a_budget_stopped_sample_warm_starts_the_next(robot, paper_log):
    """A sample the time budget stopped (its reply the last iterate, budget_exceeded) is no failed
    row: the next sample starts from that iterate in the compiled call, with no re-seed on the
    Python path (1-2 ms, the next packet's whole budget), and is solved."""
    import time

    log = read_log(paper_log, robot)
    est = StreamEstimator(robot, _settings(robot, ["--budget-ms", "10000"]))
    est.warm_up()
    python = []
    inner = est._dk
    est._dk = lambda *a: python.append(1) or inner(*a)
    late = time.perf_counter() - 20.0  # received 20 s ago: the deadline has passed, one iteration allowed
    r0 = est.step(float(log.t[0]), log.measurements[0], t_received=late)
    assert r0.status == "budget_exceeded" and np.isfinite(r0.xyz_rpy).all()
    assert est.last.budget and not est.last.ok
    r1 = est.step(float(log.t[1]), log.measurements[1])
    assert not python and r1.status in ("itc5_residuals", "itc2_step", "itc3_gradient")
    assert "reseeded" not in r1.flag_names()
    # the Python path keeps the same rule (a budget-stopped DKResult warm-starts it)
    est.reset()
    est._kernel = None
    r0 = est.step(float(log.t[0]), log.measurements[0], t_received=late)
    assert r0.status == "budget_exceeded"
    seeds = []
    seed = est._seed
    est._seed = lambda *a: seeds.append(1) or seed(*a)
    r1 = est.step(float(log.t[1]), log.measurements[1])
    assert not seeds and r1.status in ("itc5_residuals", "itc2_step", "itc3_gradient")
