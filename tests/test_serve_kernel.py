"""The compiled per-sample step of the serve estimator (solvers/serve_kernel.dk_step) gives what
the Python path gives, sample by sample, on a stream that exercises every branch it takes: the
fault gate (spikes), the exactly determined samples (attitude dropouts, plausibility checked),
failed samples (re-seeded by the Python path), the running variance factors and the inflated
std; the warm-up leaves nothing to compile for the first packets; a held reading's sigma grows
with its age."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cablepose.cli import main
from cablepose.io.logs import read_log
from cablepose.serve.estimator import StreamEstimator
from cablepose.serve.protocol import FLAG_BITS, encode_reply


@pytest.fixture(scope="module")
def paper_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("kernel") / "paper.parquet"
    assert main(["simulate", "--duration", "8", "--errors", "table3_gaussian", "--seed", "11", "--out", str(p),
                 "--quiet"]) == 0
    return p


def _settings(robot, argv=()):
    from cablepose.cli import build_parser
    from cablepose.cli.serve import serve_settings

    return serve_settings(build_parser("serve").parse_args(["serve", *argv]), robot)


def _stressed(robot, log):
    """The log with l1 noisier than the file says (factors > 1), spikes beyond the gate, attitude
    and swivel dropouts (6 residuals) and empty rows (failed samples)."""
    rng = np.random.default_rng(3)
    Z = log.measurements.copy()
    Z[:, 0] += rng.normal(scale=2.5 * robot.channel_std[0], size=len(Z))
    Z[100::37, 2] += 0.03  # l3 spikes: dropped by the gate
    Z[250:260, 4:8] = np.nan  # no swivels and no yaw: 4 lengths, roll and pitch, exactly determined
    Z[250:260, 10] = np.nan
    Z[400:403] = np.nan  # nothing: too few measurements, the next sample is re-seeded
    return Z


def _run(robot, settings, t, Z, compiled: bool):
    est = StreamEstimator(robot, settings)
    if not compiled:
        est._kernel = None
    out = []
    for i in range(len(t)):
        out.append(est.step(float(t[i]), Z[i], seq=i))
    return out, est


def test_compiled_step_equals_the_python_path(robot, paper_log):
    log = read_log(paper_log, robot)
    Z = _stressed(robot, log)
    s = _settings(robot, ["--budget-ms", "10000", "--hold-ms", "0"])  # a budget that never binds: the same decisions
    fast, ef = _run(robot, s, log.t, Z, True)
    slow, es = _run(robot, s, log.t, Z, False)
    assert ef._kernel is not None
    X1 = np.array([r.xyz_rpy for r in fast])
    X2 = np.array([r.xyz_rpy for r in slow])
    np.testing.assert_allclose(X1, X2, rtol=0, atol=1e-9)
    C1 = np.array([r.covariance for r in fast])
    C2 = np.array([r.covariance for r in slow])
    np.testing.assert_allclose(C1, C2, rtol=1e-7, atol=1e-15)
    assert [r.status for r in fast] == [r.status for r in slow]
    assert [r.flags for r in fast] == [r.flags for r in slow]
    assert [(r.used, r.dropped, r.iterations) for r in fast] == [(r.used, r.dropped, r.iterations) for r in slow]
    np.testing.assert_allclose(ef.factors, es.factors, rtol=1e-12)
    # the stream exercised what it was built to
    names = [set(r.flag_names()) for r in fast]
    # the l3 spikes (19 rows): l3 dropped, or the row refused when removing l3 or l4 fit alike
    # (dk._gated's rule: the spiked row is never solved with the spike in it)
    spikes = range(100, len(Z), 37)
    assert sum(("dropped" in names[i]) or ("suspect" in names[i]) for i in spikes) >= 15
    assert all(fast[i].status == "poorly_determined" for i in spikes if "suspect" in names[i])
    assert sum("std_inflated" in f for f in names) > 100 and ef.factors[0] > 1.5
    assert sum("no_redundancy" in f for f in names) >= 3  # rows 250-259 (the others: re-seeded or no pose)
    assert {r.status for r in fast[400:403]} == {"too_few_measurements"}
    assert fast[403].status in ("itc5_residuals", "itc2_step", "itc3_gradient")


def test_kernel_flag_bits_are_the_protocol_s():
    from cablepose.solvers import serve_kernel as sk

    assert (sk._DROPPED, sk._SUSPECT, sk._NO_REDUNDANCY, sk._BUDGET, sk._STD_INFLATED, sk._WARMING_UP) == tuple(
        FLAG_BITS[k] for k in ("dropped", "suspect", "no_redundancy", "budget", "std_inflated", "warming_up"))
    assert sk.NEED_REFERENCE_COVARIANCE > 1 << max(FLAG_BITS.values())


def test_warm_up_leaves_nothing_to_compile(robot, paper_log):
    """After warm_up no numba kernel gets a new compiled version while a stressed stream is served
    (a first-use compilation is tens of milliseconds: a packet must never pay it)."""
    import numba

    import cablepose.solvers.kernels as K
    import cablepose.solvers.leverage as L
    import cablepose.solvers.serve_kernel as S

    def versions():
        return {f"{mod.__name__}.{k}": len(v.signatures) for mod in (K, L, S) for k, v in vars(mod).items()
                if isinstance(v, numba.core.registry.CPUDispatcher)}

    log = read_log(paper_log, robot)
    Z = _stressed(robot, log)
    Z[np.arange(len(Z)) % 3 != 0, 8:] = np.nan  # an AHRS at a third of the rate, held
    est = StreamEstimator(robot, _settings(robot, ["--delay-ms", "swivels=3", "--hold-ms", "25"]))
    est.warm_up()
    before = versions()
    held = 0
    for i in range(len(log.t)):
        r = est.step(float(log.t[i]), Z[i], t_control=float(log.t[i]) + 0.01 if i % 3 else math.nan)
        held += "held" in r.flag_names()
    assert versions() == before
    assert held > len(Z) / 2


def test_auto_hold_learns_the_period_and_grows_the_sigma(robot, tmp_path):
    """1 kHz encoders, a 100 Hz AHRS: hold 'auto' learns the 10 ms period and holds the attitude
    in the 9 packets without one; the held reading's sigma grows with its age, so the std of the
    pose does too; the poses are solutions (not the sl-only rows of no hold)."""
    p = tmp_path / "swing.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--duration", "3",
                 "--errors", "table3_gaussian", "--seed", "2", "--out", str(p), "--quiet"]) == 0
    log = read_log(p, robot)
    est = StreamEstimator(robot, _settings(robot, ["--budget-ms", "10000"]))  # the default: hold auto
    none = StreamEstimator(robot, _settings(robot, ["--budget-ms", "10000", "--hold-ms", "0"]))
    held, sol_auto, sol_none, age_std = 0, 0, 0, {}
    for i in range(len(log.t)):
        r = est.step(float(log.t[i]), log.measurements[i])
        q = none.step(float(log.t[i]), log.measurements[i])
        if i < 1000:
            continue
        held += "held" in r.flag_names()
        sol_auto += r.status.startswith("itc")
        sol_none += q.status.startswith("itc")
        if r.status.startswith("itc"):
            age_std.setdefault(i % 10, []).append(math.sqrt(np.trace(r.covariance[:3, :3])))
    n = len(log.t) - 1000
    assert 0.85 * n <= held <= 0.92 * n  # 9 in 10
    assert sol_auto > 0.95 * n and sol_none < 0.2 * n
    ages = sorted(age_std, key=lambda k: np.mean(age_std[k]))
    std = [np.median(age_std[k]) for k in range(10)]
    assert max(std) > 1.05 * min(std), std  # older held readings, larger std
    assert len(ages) == 10


@pytest.mark.parametrize("argv", [["--hold-ms", "auto"], ["--hold-ms", "11", "--delay-ms", "attitude=10"],
                                  ["--hold-ms", "auto", "--delay-ms", "attitude=10,swivels=2"]])
def test_stream_by_stream_readings_equal_the_channel_rules(robot, tmp_path, argv):
    """The quick stream-by-stream handling of held and delayed readings gives what the channel-by-
    channel rules give (poses, covariances, flags), on a 1 kHz log with a 100 Hz AHRS and a few
    packets where only part of a stream is present."""
    p = tmp_path / "swing.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--duration", "1.5",
                 "--errors", "table3_gaussian", "--seed", "4", "--out", str(p), "--quiet"]) == 0
    log = read_log(p, robot)
    Z = log.measurements.copy()
    Z[700:705, 9] = np.nan  # pitch missing alone: a partial attitude
    Z[900:903, 2] = np.nan  # one length missing
    s = _settings(robot, [*argv, "--budget-ms", "10000"])
    quick = StreamEstimator(robot, s)
    ref = StreamEstimator(robot, s)
    ref._stream_readings = lambda *a: None
    ref.lean = False  # (the lean lane has its own test: test_lean_lane_equals_the_general_step)
    held = 0
    for i in range(len(log.t)):
        r1 = quick.step(float(log.t[i]), Z[i])
        held += "held" in r1.flag_names()
        r2 = ref.step(float(log.t[i]), Z[i])
        np.testing.assert_allclose(r1.xyz_rpy, r2.xyz_rpy, rtol=0, atol=1e-12, err_msg=f"row {i}")
        np.testing.assert_allclose(r1.covariance, r2.covariance, rtol=1e-9, atol=1e-18, err_msg=f"row {i}")
        assert (r1.status, r1.flags, r1.horizon_s) == (r2.status, r2.flags, r2.horizon_s), i
    assert held > 0.8 * len(log.t)  # the AHRS held in 9 packets of 10


def test_compiled_motion_fit_equals_the_numpy_fit(monkeypatch):
    """PoseHistory's compiled constant-velocity fit (serve_kernel.fit_cv) equals its numpy fit."""
    from cablepose.models.lie import so3_exp
    from cablepose.serve import motion

    rng = np.random.default_rng(5)
    hist = [motion.PoseHistory(0.06), motion.PoseHistory(0.06)]
    R = np.eye(3)
    for k in range(400):  # more than the buffer holds: the arrays shift
        R = so3_exp(rng.normal(scale=0.01, size=(1, 3)))[0] @ R
        p = np.array([0.001 * k, np.sin(0.01 * k), 0.5]) + rng.normal(scale=1e-4, size=3)
        for h in hist:
            h.add(0.001 * k, R, p)
    fits = [hist[0].fit()]
    monkeypatch.setattr(motion, "_fit_cv", None)
    fits.append(hist[1].fit())
    for name in ("coef", "xtx_inv", "s2"):
        np.testing.assert_allclose(getattr(fits[0], name), getattr(fits[1], name), rtol=1e-9, atol=1e-15)
    assert len(hist[0]) == 61 and fits[0].t0 == fits[1].t0


def test_compiled_pose_history_equals_its_python_methods():
    """serve_kernel.history_add / history_fit (the fused lane's) leave PoseHistory's arrays as its
    Python add / fit do, through the buffer's shifts, the window's trimming and the refits."""
    from cablepose.models.lie import so3_exp
    from cablepose.serve import motion
    from cablepose.solvers.serve_kernel import history_add, history_fit

    rng = np.random.default_rng(8)
    py, nb = motion.PoseHistory(0.06), motion.PoseHistory(0.06)
    R = np.eye(3)
    states = set()
    for k in range(700):  # more than the buffer holds (512 rows): shifts
        R = so3_exp(rng.normal(scale=0.01, size=(1, 3)))[0] @ R
        p = np.array([0.001 * k, np.sin(0.01 * k), 0.5]) + rng.normal(scale=1e-4, size=3)
        t = 0.001 * k + (0.05 if k > 300 else 0.0)  # a gap: the window trims to one pose, then refills
        py.add(t, R, p)
        history_add(t, R, p, nb._t, nb._R, nb._p, nb.hist, nb.fit_t0, nb.history_s, nb.refit_s)
        if k % 3 == 0:
            f = py.fit()
            st = history_fit(nb._t, nb._R, nb._p, nb.hist, nb.fit_t0, nb.fit_coef, nb.fit_xtx, nb.fit_s2, nb.fit_R0,
                             nb.fit_p0)
            states.add(int(st))
            g = nb.fit()
            assert f.ok == g.ok == (st == 1) and (f.t0 == g.t0 or not f.ok)
            if f.ok:
                for name in ("coef", "xtx_inv", "s2", "R0", "p0"):
                    np.testing.assert_array_equal(getattr(f, name), getattr(g, name))
        np.testing.assert_array_equal(py.hist[:3], nb.hist[:3])
        a, b = py.hist[:2]
        for name in ("_t", "_R", "_p"):
            np.testing.assert_array_equal(getattr(py, name)[a:b], getattr(nb, name)[a:b])
    assert states == {1, 2}  # fitted, and too few poses after the gap


def test_compiled_hold_bookkeeping_equals_its_numpy_twin(robot, tmp_path):
    """serve_kernel.hold_streams (the per-stream hold bookkeeping in one compiled call) and its
    numpy twin (StreamEstimator._stream_bookkeeping, used without numba) give the same replies on a
    1 kHz log with a 100 Hz AHRS and packets with part of a stream."""
    p = tmp_path / "swing.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--duration", "1.2",
                 "--errors", "table3_gaussian", "--seed", "6", "--out", str(p), "--quiet"]) == 0
    log = read_log(p, robot)
    Z = log.measurements.copy()
    Z[600:604, 9] = np.nan  # a partial attitude: the channel rules
    s = _settings(robot, ["--budget-ms", "10000"])
    compiled, twin = StreamEstimator(robot, s), StreamEstimator(robot, s)
    assert compiled._hold_streams is not None
    twin._hold_streams = None  # (also keeps the twin off the lean lane, which needs the compiled bookkeeping)
    held = 0
    for i in range(len(log.t)):
        r1, r2 = compiled.step(float(log.t[i]), Z[i]), twin.step(float(log.t[i]), Z[i])
        held += "held" in r1.flag_names()
        np.testing.assert_array_equal(r1.xyz_rpy, r2.xyz_rpy, err_msg=f"row {i}")
        np.testing.assert_allclose(r1.covariance, r2.covariance, rtol=1e-12, atol=0, err_msg=f"row {i}")
        assert (r1.status, r1.flags, r1.used, r1.dropped) == (r2.status, r2.flags, r2.used, r2.dropped), i
    for name in ("held", "held_t", "held_arrival", "_gap", "_limit"):
        np.testing.assert_array_equal(getattr(compiled, name), getattr(twin, name))
    assert held > 0.8 * len(log.t)


def test_held_attitude_sigma_counts_the_undeclared_latency(robot, tmp_path):
    """A held AHRS reading's sigma counts (attitude rate x the latency's prior std)^2 while the
    delay is undeclared: with the robot file's 10 ms prior the held rows' rotation std is wider
    than with a prior of 0, the fresh rows' is not (their sigma is the file's, as offline); a
    declared delay sets the prior to 0."""
    from dataclasses import replace

    assert robot.attitude_latency_std_s == pytest.approx(0.010)  # the prototype's file
    p = tmp_path / "swing.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--duration", "2",
                 "--errors", "table3_gaussian", "--seed", "8", "--out", str(p), "--quiet"]) == 0
    log = read_log(p, robot)
    s = _settings(robot, ["--budget-ms", "10000", "--latency-prior"])
    assert StreamEstimator(robot, _settings(robot, ["--budget-ms", "10000"]))._latency_prior_s == 0.0  # default off
    prior = StreamEstimator(robot, s)
    none = StreamEstimator(replace(robot, attitude_latency_std_s=0.0), s)
    assert prior._latency_prior_s == pytest.approx(0.010) and none._latency_prior_s == 0.0
    declared = StreamEstimator(robot, _settings(robot, ["--delay-ms", "attitude=10", "--latency-prior"]))
    assert declared._latency_prior_s == 0.0
    held_ratio, fresh_ratio = [], []
    for i in range(len(log.t)):
        r1 = prior.step(float(log.t[i]), log.measurements[i])
        r2 = none.step(float(log.t[i]), log.measurements[i])
        if i < 300 or not (np.isfinite(r1.covariance).all() and np.isfinite(r2.covariance).all()):
            continue
        ratio = math.sqrt(np.trace(r1.covariance[:3, :3]) / np.trace(r2.covariance[:3, :3]))
        if "held" in r1.flag_names():
            held_ratio.append(ratio)
        elif np.isfinite(log.measurements[i, 8:]).all():
            fresh_ratio.append(ratio)
    assert len(held_ratio) > 0.8 * (len(log.t) - 300) and len(fresh_ratio) > 50
    assert np.median(held_ratio) > 1.2, np.median(held_ratio)  # the swing's rates: a wider attitude std
    assert abs(np.median(fresh_ratio) - 1.0) < 0.05, np.median(fresh_ratio)


@pytest.mark.parametrize("argv", [[], ["--hold-ms", "11", "--delay-ms", "attitude=10"],
                                  ["--delay-ms", "attitude=10,swivels=2"], ["--no-compensation"]])
def test_lean_lane_equals_the_general_step(robot, tmp_path, argv):
    """StreamEstimator._lean_step (the usual packet with less Python) gives exactly what the
    general step gives, reply field by reply field and in the state it leaves, on a 1 kHz swing
    with a 100 Hz AHRS stressed with every branch: gated spikes (the Python path), empty rows
    (re-seeds), a partial attitude and an out-of-range length (the general path), requested
    control instants (prediction), and with delayed lengths or swivels (the general rules)."""
    p = tmp_path / "swing.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--duration", "1.5",
                 "--errors", "table3_gaussian", "--seed", "9", "--out", str(p), "--quiet"]) == 0
    log = read_log(p, robot)
    Z = _stressed(robot, log)
    Z[700:704, 9] = np.nan  # pitch missing alone: a partial attitude
    Z[800, 1] = 50.0  # a length beyond its range
    s = _settings(robot, [*argv, "--budget-ms", "10000"])
    lean, ref = StreamEstimator(robot, s), StreamEstimator(robot, s)
    assert lean.lean
    ref.lean = False
    calls = {"lean": 0, "done": 0}
    inner = lean._lean_step

    def counted(*a):
        calls["lean"] += 1
        r = inner(*a)
        calls["done"] += r is not None
        return r

    lean._lean_step = counted
    fields = ("seq", "status", "t_pose", "horizon_s", "iterations", "flags", "used", "dropped", "n_channels")
    names, statuses, payloads = set(), [], 0
    for i in range(len(log.t)):
        tc = float(log.t[i]) + 0.01 if i % 3 == 0 else math.nan
        r1, r2 = lean.step(float(log.t[i]), Z[i], t_control=tc, seq=i), ref.step(float(log.t[i]), Z[i], t_control=tc,
                                                                                  seq=i)
        assert [getattr(r1, f) for f in fields] == [getattr(r2, f) for f in fields], i
        np.testing.assert_array_equal(r1.xyz_rpy, r2.xyz_rpy, err_msg=f"row {i}")
        np.testing.assert_array_equal(r1.covariance, r2.covariance, err_msg=f"row {i}")
        # the wire: the fused lane's reply carries its payload (with_payload), the general one is gathered
        w1, w2 = encode_reply(r1), encode_reply(r2)
        assert w1[:32] + w1[40:] == w2[:32] + w2[40:], i  # (bytes 32-40: the solve time)
        payloads += "_payload" in r1.__dict__
        names |= set(r1.flag_names())
        statuses.append(r1.status)
    for name in ("held", "held_t", "held_arrival", "_gap", "_limit", "factors", "e2"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(ref, name))
    assert (lean.rows, lean.e2_rows, lean.iter_cost > 0) == (ref.rows, ref.e2_rows, True)
    assert calls["lean"] == len(log.t) and calls["done"] >= 0.99 * len(log.t) - 10  # the general path: rows 700-703, 800
    assert {"dropped", "std_inflated", "held"} <= names  # "dropped": the gate's re-solves, on the Python path
    assert statuses.count("poorly_determined") >= 3  # gated spikes
    assert ("predicted" in names) == ("--no-compensation" not in argv)
    if not any("swivels" in a for a in argv):  # (late swivels: the general rules, _lean_rest)
        assert payloads >= 0.5 * len(log.t)  # the fused lane (lean_packet) answered most packets


def test_sorted_ring_medians_equal_the_numpy_refresh():
    """e2_push keeps each channel's sorted copy of the variance factors' ring in step (one shift per
    row) and refreshes the factors from it: the same factors as StreamEstimator._update_factors'
    np.median over the ring, at every refresh, through the ring's wrap-around, with NaN entries
    (unused channels), ties and channels that never reach MIN_ROWS values."""
    from cablepose.solvers.honest import MIN_ROWS
    from cablepose.solvers.serve_kernel import _MEDIAN_CHI2_1, e2_push

    rng = np.random.default_rng(5)
    rows, m, every = 50, 5, 7
    buf = np.full((rows, m), np.nan)
    count = np.zeros(1, dtype=np.int64)
    srt, n = np.empty((m, rows)), np.zeros(m, dtype=np.int64)
    factors = np.ones(m)
    refreshes = 0
    for i in range(400):
        row = rng.chisquare(1, m) * np.array([1.0, 4.0, 0.5, 9.0, 2.0])
        row[rng.random(m) < 0.2] = np.nan
        row[4] = np.nan if i % 9 else 3.0  # channel 4: too few values for a factor
        if i % 11 == 0:
            row[1] = 2.5  # ties
        e2_push(row, buf, count, srt, n, factors, MIN_ROWS, every)
        for j in range(m):  # the sorted copy is the ring's finite values
            v = np.sort(buf[:, j][np.isfinite(buf[:, j])])
            np.testing.assert_array_equal(srt[j, : n[j]], v)
        if count[0] % every == 0 or count[0] == MIN_ROWS:
            refreshes += 1
            ref = np.ones(m)
            for j in range(m):
                v = buf[: min(count[0], rows), j]
                v = v[np.isfinite(v)]
                if v.size >= MIN_ROWS:
                    ref[j] = np.sqrt(float(np.median(v)) / _MEDIAN_CHI2_1)
            np.testing.assert_array_equal(factors, np.maximum(1.0, ref))
    assert refreshes > 40 and factors[4] == 1.0 and factors[3] > 2.0


def test_compiled_whitened_cost_equals_faults_bit_for_bit():
    from cablepose.solvers.faults import whitened_cost as ref
    from cablepose.solvers.serve_kernel import whitened_cost

    rng = np.random.default_rng(1)
    for m in (5, 8, 11, 15, 17, 27):
        for _ in range(20):
            r = rng.normal(size=m) * 10.0 ** rng.uniform(-6, 0, m)
            r[rng.random(m) < 0.2] = np.nan
            std = rng.uniform(1e-4, 1e-2, m)
            assert whitened_cost(r, std) == ref(r, std)[0]


def _gated_stream(robot, log):
    """Readings with spikes beyond the gate of every kind: a length (dropped), a swivel and an
    attitude angle, two at once, one just beyond the gate, and on the exactly-redundant rows."""
    Z = log.measurements.copy()
    std = robot.channel_std
    Z[60::23, 2] += 0.03  # l3: dropped
    Z[71::41, 5] += 40 * std[5]  # a swivel
    Z[83::59, 9] += 30 * std[9]  # pitch
    Z[97::67, [0, 6]] += [0.02, 25 * std[6]]  # two at once: dropped one after the other, or refused
    Z[111::71, 1] += 4.2 * std[1]  # just beyond the gate: kept whole or dropped, as the rule says
    return Z


def test_compiled_gate_equals_the_python_gate(robot, paper_log):
    """A reading beyond the fault gate is decided inside the compiled call (serve_kernel.gate_step):
    the same poses, covariances, statuses, flags, used and dropped channels and iterations as the
    old lane, which hands such a sample back to the Python path (StreamEstimator._gated), and the
    same variance factors after the stream; the new lane hands no gated sample back."""
    from cablepose.solvers.serve_kernel import IPAR

    log = read_log(paper_log, robot)
    Z = _gated_stream(robot, log)
    s = _settings(robot, ["--hold-ms", "0", "--budget-ms", "10000"])  # a budget that never binds
    new, old = StreamEstimator(robot, s), StreamEstimator(robot, s)
    old._ipar[IPAR["gate_compiled"]] = 0
    for est in (new, old):  # compiled before the stream: a first-use compilation must not eat the budget
        est.warm_up()
    calls = {"new": 0, "old": 0}
    for est, key in ((new, "new"), (old, "old")):
        inner = est._dk

        def counted(*a, _inner=inner, _key=key):
            calls[_key] += 1
            return _inner(*a)

        est._dk = counted
    gated, kinds = 0, set()
    for i in range(len(log.t)):
        r1 = new.step(float(log.t[i]), Z[i], seq=i)
        r2 = old.step(float(log.t[i]), Z[i], seq=i)
        names = set(r2.flag_names())
        gated += bool(names & {"dropped", "suspect"})
        kinds |= names & {"dropped", "suspect"}
        assert (r1.status, r1.flags, r1.used, r1.dropped, r1.iterations) == (
            r2.status, r2.flags, r2.used, r2.dropped, r2.iterations), i
        np.testing.assert_allclose(r1.xyz_rpy, r2.xyz_rpy, rtol=0, atol=1e-9, err_msg=f"row {i}")
        np.testing.assert_allclose(r1.covariance, r2.covariance, rtol=1e-7, atol=1e-15, err_msg=f"row {i}")
    assert gated >= 40 and kinds == {"dropped", "suspect"}
    assert calls["old"] >= gated and calls["new"] <= calls["old"] - gated
    np.testing.assert_array_equal(new.factors, old.factors)
    assert new.e2_rows == old.e2_rows > 100


def test_condition_bound_gives_the_rank_check_s_decisions(robot, paper_log):
    """kernels._cond_upper_bound bounds the condition number from above, and sample_gn with
    cond_bound (the serve kernel's solves) returns what it returns without, on every sample of a
    log, with the rank check's limit far below, at and beyond the samples' condition numbers."""
    from cablepose.solvers.kernels import _cond_upper_bound, geometry_cached, sample_gn

    rng = np.random.default_rng(2)
    for _ in range(200):
        QA = np.zeros((11, 7))
        QA[:6, :6] = np.triu(rng.normal(size=(6, 6)) * np.exp(rng.uniform(-6, 6, size=6)))
        assert _cond_upper_bound(QA) >= np.linalg.cond(QA[:6, :6]) * (1 - 1e-9)
    QA = np.zeros((11, 7))
    QA[:6, :6] = np.triu(np.ones((6, 6)))
    QA[3, 3] = 0.0
    assert not _cond_upper_bound(QA) <= 1e300  # singular: no bound, the SVD decides
    log = read_log(paper_log, robot)
    geo = tuple(geometry_cached(robot))
    std = np.ascontiguousarray(robot.channel_std, dtype=float)
    is_angle = np.zeros(robot.n_channels, dtype=np.bool_)
    is_angle[robot.angle_channels] = True
    tol = 3.0 * std
    rows = range(0, len(log.t), 97)

    def both(i, max_cond):
        z = np.ascontiguousarray(log.measurements[i], dtype=float)
        R0, p0 = np.eye(3), np.array([0.0, 0.0, 0.5])
        out = [sample_gn(z, std, is_angle, tol, True, 0.0, 50, 1, 1e-10, 1e-10, max_cond, 10.0, R0, p0, *geo, False,
                         np.zeros(3), np.ones(6), 1.0, 0.0, 1.0, 0.0, flag) for flag in (False, True)]
        (c0, k0, r0, _, _, _, cond0, cov0, Ra, pa), (c1, k1, r1, _, _, _, cond1, cov1, Rb, pb) = out
        assert (c0, k0) == (c1, k1), (i, max_cond)
        for a, b in ((r0, r1), (cov0, cov1), (Ra, Rb), (pa, pb)):
            np.testing.assert_array_equal(a, b)
        assert not cond1 < cond0 * (1 - 1e-9)  # the bound, or the condition itself
        return c0, cond0, cond1

    conds, bounds = np.array([both(i, 1e6)[1:] for i in rows]).T  # the samples' condition numbers (the SVD's)
    assert np.isfinite(conds).all() and (bounds > conds).mean() > 0.9  # the bound decided (no SVD) on most
    for limit in (0.5 * conds.min(), np.median(conds), 1.5 * np.median(conds), 2.0 * conds.max()):
        codes = [both(i, limit)[0] for i in rows]
        n6 = codes.count(6)  # rank deficient: the limit below the sample's condition at some iterate
        if limit < conds.min():
            assert n6 == len(codes)
        elif limit > conds.max():
            assert n6 < len(codes)
