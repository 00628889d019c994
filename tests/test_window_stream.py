"""The streaming window of ``serve --mode window`` (serve/window_stream.StreamWindow, one compiled
call per sample): in its exact setting it equals SlidingWindow.add sample by sample (poses, twists,
statuses, messages, covariances); its defaults stay within a small fraction of the std of it; the
edge cases (start-up, a time gap, NaN channels and rows, late and non-finite input) follow the
window's rules; the q update on the worker thread equals the same update run in line."""

from __future__ import annotations

import numpy as np
import pytest

from cablepose.cli import main
from cablepose.io.logs import read_log
from cablepose.models.lie import so3_log
from cablepose.models.rotations import rotation_from_rpy
from cablepose.smoothing import window_step
from cablepose.smoothing.window import SlidingWindow

pytestmark = pytest.mark.skipif(not window_step.available(), reason="the compiled window needs numba")

from cablepose.serve.window_stream import StreamWindow  # noqa: E402

EXACT = dict(relin_rows=0, psd_delay_s=None)


@pytest.fixture(scope="module")
def swing(tmp_path_factory, robot):
    p = tmp_path_factory.mktemp("wstream") / "swing.parquet"
    assert main(["simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100", "--duration", "3.2",
                 "--errors", "table3_gaussian", "--seed", "7", "--out", str(p), "--quiet"]) == 0
    return read_log(p, robot)


def _feed(w, t, Z):
    out = []
    for ti, z in zip(t, Z):
        u = w.add(ti, z)
        cov = w.covariance(u.key) if u.key is not None else np.full((6, 6), np.nan)
        tw = w.twist(u.key) if u.key is not None else np.full(6, np.nan)
        out.append((u.key, u.xyz_rpy.copy(), u.status.value, u.message, cov, tw))
    return out


def _assert_same(a, b, atol=0.0):
    assert [x[0] for x in a] == [x[0] for x in b]
    assert [x[2] for x in a] == [x[2] for x in b]
    assert [x[3] for x in a] == [x[3] for x in b]
    for k in (1, 4, 5):
        np.testing.assert_allclose(np.array([x[k] for x in a]), np.array([x[k] for x in b]), rtol=0, atol=atol,
                                   equal_nan=True)


def test_exact_setting_equals_the_window(robot, swing):
    """2.5 s at 1 kHz, including the window's first q update (t = 2 s): equal to round-off
    (the same kernels in the same order: measured bit for bit)."""
    n = 2500
    ref = _feed(SlidingWindow(robot, 0.2, sensors="sli"), swing.t[:n], swing.measurements[:n])
    w = StreamWindow(robot, 0.2, sensors="sli", **EXACT)
    got = _feed(w, swing.t[:n], swing.measurements[:n])
    assert w.compiled_updates == n - 1  # every sample after the first took the compiled path
    assert len(w.psd_history) == 1
    _assert_same(ref, got, atol=1e-12)


def _std_ratio(ref, got):
    """Pose differences (position, rotation) over the window's std, per sample."""
    Xa, Xb = np.array([x[1] for x in ref]), np.array([x[1] for x in got])
    C = np.array([x[4] for x in ref])
    sp = np.sqrt(np.trace(C[:, 3:, 3:], axis1=1, axis2=2))
    sr = np.sqrt(np.trace(C[:, :3, :3], axis1=1, axis2=2))
    dp = np.linalg.norm(Xa[:, :3] - Xb[:, :3], axis=1)
    Ra, Rb = rotation_from_rpy(Xa[:, 3:]), rotation_from_rpy(Xb[:, 3:])
    dr = np.linalg.norm(so3_log(np.einsum("nji,njk->nik", Ra, Rb)), axis=1)
    return dp / sp, dr / sr


def test_defaults_stay_within_a_fraction_of_the_std(robot, swing):
    """The served defaults: only the newest 8 states relinearized (with the first q update in
    line: < 0.1 std from the window; measured on a 12 s swing: max 0.034, p99 0.014 std), and
    the first q update (t = 2 s) computed on the worker thread and applied 0.05 s later
    (``psd_first_delay_s``): the replies in between keep the start q, so they differ more, there
    only (measured: 0.79 std at most, 124 rows, t = 2.016-2.139 s), at an error against the truth
    within 5% of the window's over that half second (measured +3.6% / +0.3%)."""
    from cablepose.models.rotations import rotation_angle_between

    n = 3000
    ref = _feed(SlidingWindow(robot, 0.2, sensors="sli"), swing.t[:n], swing.measurements[:n])
    w = StreamWindow(robot, 0.2, sensors="sli", psd_first_delay_s=None)
    got = _feed(w, swing.t[:n], swing.measurements[:n])
    w.close()
    assert [x[2] for x in ref] == [x[2] for x in got]
    rp, rr = _std_ratio(ref, got)
    assert np.nanmax(rp) < 0.1 and np.nanmax(rr) < 0.1
    assert np.nanmax(rp) > 0.0  # the bound on relinearization does change something (the test can fail)
    w = StreamWindow(robot, 0.2, sensors="sli", psd_wait=True)  # applied at 2.05 s, however slow the machine
    got = _feed(w, swing.t[:n], swing.measurements[:n])
    w.close()
    assert [x[2] for x in ref] == [x[2] for x in got]
    assert [h[0] for h in w.psd_history] == [2.0]
    rp, rr = _std_ratio(ref, got)
    apart = np.flatnonzero((rp > 0.1) | (rr > 0.1))
    assert apart.size > 0  # the delay is real
    t_apart = swing.t[apart]
    assert t_apart.min() > 2.0 and t_apart.max() < 2.0 + 0.05 + 0.2  # the delay, then the lag
    assert np.nanmax(rp) < 1.0 and np.nanmax(rr) < 1.0
    span = slice(1900, 2400)  # 1.9-2.4 s: the update, the delay, the lag
    truth = swing.ground_truth[span]
    Xa, Xb = (np.array([x[1] for x in o])[span] for o in (ref, got))
    pos = [np.linalg.norm(X[:, :3] - truth[:, :3], axis=1).mean() for X in (Xa, Xb)]
    rot = [rotation_angle_between(rotation_from_rpy(X[:, 3:]), rotation_from_rpy(truth[:, 3:])).mean()
           for X in (Xa, Xb)]
    assert pos[1] < 1.05 * pos[0] and rot[1] < 1.05 * rot[0]


def _doctored(robot, log):
    """Start-up at once, a 0.15 s gap (less than the lag: no restart), rows and channels
    missing, an infinite reading, a repeated and an earlier time."""
    n = robot.n_cables
    t = np.array(log.t[:1400], dtype=float)
    Z = np.array(log.measurements[:1400], dtype=float)
    keep = np.ones(t.size, dtype=bool)
    keep[600:750] = False  # the gap
    Z[300:340] = np.nan  # whole rows missing: bridged
    Z[400:500, n:2 * n] = np.nan  # swivels missing
    Z[500:520, 2 * n:] = np.nan  # attitude missing
    Z[520:540, :3] = np.nan  # 3 lengths missing
    Z[900, 1] = np.inf
    t, Z = t[keep], Z[keep]
    t = np.insert(t, 1000, t[999])  # a repeated time
    Z = np.insert(Z, 1000, Z[999], axis=0)
    t = np.insert(t, 1100, t[1050])  # an earlier time
    Z = np.insert(Z, 1100, Z[1050], axis=0)
    t[1200] = np.nan
    return t, Z


def test_edge_cases_follow_the_window(robot, swing):
    t, Z = _doctored(robot, swing)
    ref = _feed(SlidingWindow(robot, 0.2, sensors="sli"), t, Z)
    got = _feed(StreamWindow(robot, 0.2, sensors="sli", **EXACT), t, Z)
    _assert_same(ref, got, atol=1e-12)
    statuses = [x[2] for x in got]
    assert statuses[0] == "smoothed"  # the first sample: the window's start (DK) path
    assert set(statuses[300:340]) == {"bridged"}
    assert statuses[1000] == statuses[1100] == statuses[1200] == "rejected"
    assert "infinite reading(s) dropped" in got[750][3]  # row 900, after the 150-row gap


def test_defaults_on_the_edge_cases(robot, swing):
    """The same doctored log with the served defaults: same statuses, within 0.1 std."""
    t, Z = _doctored(robot, swing)
    ref = _feed(SlidingWindow(robot, 0.2, sensors="sli"), t, Z)
    got = _feed(StreamWindow(robot, 0.2, sensors="sli"), t, Z)
    assert [x[2] for x in ref] == [x[2] for x in got]
    rp, rr = _std_ratio(ref, got)
    assert np.nanmax(rp) < 0.1 and np.nanmax(rr) < 0.1


def test_q_on_the_worker_thread_equals_the_update_in_line(robot, swing):
    """Periodic q updates every 0.5 s (psd_update_s): computed on the thread and applied
    psd_delay_s later, equal to the same update computed at once and applied at the same
    sample; and not equal to applying it at once (the delay is real)."""
    n = 3000
    kw = dict(sensors="sli", psd_update_s=0.5, relin_rows=0, psd_wait=True)
    a = StreamWindow(robot, 0.2, psd_delay_s=0.1, psd_thread=True, **kw)
    b = StreamWindow(robot, 0.2, psd_delay_s=0.1, psd_thread=False, **kw)
    c = StreamWindow(robot, 0.2, psd_delay_s=None, **kw)
    ra = _feed(a, swing.t[:n], swing.measurements[:n])
    rb = _feed(b, swing.t[:n], swing.measurements[:n])
    rc = _feed(c, swing.t[:n], swing.measurements[:n])
    a.close()
    assert len(a.psd_history) >= 4
    assert [h[0] for h in a.psd_history] == [h[0] for h in b.psd_history]
    np.testing.assert_array_equal(np.array([h[1] for h in a.psd_history]), np.array([h[1] for h in b.psd_history]))
    _assert_same(ra, rb, atol=0.0)
    assert not np.allclose(np.array([x[1] for x in ra]), np.array([x[1] for x in rc]), rtol=0, atol=1e-12)


def test_a_late_q_update_never_blocks_a_sample(robot, swing, monkeypatch):
    """The serve default (psd_wait False): a q update not finished at its time is not waited
    for; it applies at the first sample after it finished (counted in psd_late)."""
    import threading

    from cablepose.serve import window_stream as wsm

    go = threading.Event()
    q_new = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.1])

    def slow(*args):
        go.wait(60)
        return q_new

    monkeypatch.setattr(wsm, "_psd_job", slow)
    w = StreamWindow(robot, 0.2, sensors="sli")
    _feed(w, swing.t[:2300], swing.measurements[:2300])  # the first update was due at 2.05 s
    assert w.psd_late == 1 and w.psd_waits == 0 and not w.psd_history
    assert not np.array_equal(w.q, q_new)
    go.set()
    w._psd_job[1].result()
    _feed(w, swing.t[2300:2400], swing.measurements[2300:2400])
    w.close()
    assert [h[0] for h in w.psd_history] == [2.0]
    np.testing.assert_array_equal(w.q, q_new)


def test_bad_options(robot):
    with pytest.raises(ValueError, match="relin_rows"):
        StreamWindow(robot, 0.2, relin_rows=-1)
    with pytest.raises(ValueError, match="psd_delay_s"):
        StreamWindow(robot, 0.2, psd_delay_s=float("nan"))


def _serve(robot, argv):
    from cablepose.cli import build_parser
    from cablepose.cli.serve import serve_settings
    from cablepose.serve.estimator import StreamEstimator

    args = build_parser("serve").parse_args(["serve", *argv])
    return StreamEstimator(robot, serve_settings(args, robot))


def test_served_window_matches_the_causal_window(robot, swing):
    """The serve estimator (--mode window, readings used as they come: --hold-ms 0, a budget that
    never binds) replayed over the log: its replies are the window's newest-state estimates
    within 0.1 std, with the window's statuses; and with the exact setting, equal."""
    from cablepose.serve.protocol import FLAG_BITS

    n = 1500
    t, Z = swing.t[:n], swing.measurements[:n]
    ref = _feed(SlidingWindow(robot, 0.2, sensors="sli"), t, Z)
    for exact in (False, True):
        est = _serve(robot, ["--mode", "window", "--lag", "0.2", "--hold-ms", "0", "--budget-ms", "10000"])
        if exact:
            est.window.relin_rows, est.window.psd_delay_s = 0, None
        got = []
        for i in range(n):
            r = est.step(float(t[i]), Z[i], seq=i)
            assert r.flags >> FLAG_BITS["window"] & 1 and not r.flags >> FLAG_BITS["budget"] & 1
            got.append((i, r.xyz_rpy, r.status, "", r.covariance, np.zeros(6)))
        est.window.close()
        assert [x[2] for x in ref] == [x[2] for x in got]
        X = np.array([x[1] for x in got])
        assert np.isfinite(X).all()
        if exact:
            np.testing.assert_allclose(X, np.array([x[1] for x in ref]), rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.array([x[4] for x in got]), np.array([x[4] for x in ref]), rtol=0,
                                       atol=1e-12)
        else:
            rp, rr = _std_ratio(ref, got)
            assert np.nanmax(rp) < 0.1 and np.nanmax(rr) < 0.1


def test_a_short_budget_gives_the_light_update_flagged(robot, swing):
    """No time left (a budget far below one update): every reply is flagged budget, every update
    after the first (the window's start) is the light one, still a pose with a finite std, never
    far from the window."""
    from cablepose.serve.protocol import FLAG_BITS

    n = 600
    t, Z = swing.t[:n], swing.measurements[:n]
    ref = _feed(SlidingWindow(robot, 0.2, sensors="sli"), t, Z)
    est = _serve(robot, ["--mode", "window", "--lag", "0.2", "--hold-ms", "0", "--budget-ms", "0.001"])
    flagged, got = [], []
    for i in range(n):
        r = est.step(float(t[i]), Z[i], seq=i)
        flagged.append(bool(r.flags >> FLAG_BITS["budget"] & 1))
        got.append((i, r.xyz_rpy, r.status, "", r.covariance, np.zeros(6)))
    est.window.close()
    assert all(flagged)
    assert np.isfinite(np.array([x[1] for x in got])).all()
    assert np.isfinite(np.array([x[4] for x in got])).all()
    rp, rr = _std_ratio(ref, got)
    assert np.nanmax(rp[200:]) < 1.0 and np.nanmax(rr[200:]) < 1.0


def test_window_warm_up_leaves_nothing_to_compile(robot, swing):
    """serve --mode window after its warm-up: no numba kernel on the packet path or the q
    worker's (the window step, the chain kernels, batch DK, the evidence search) gets a new
    compiled version over a stream past the first q update (a first-use compilation is tens of
    milliseconds: a packet must never pay it), and that update is applied."""
    import numba

    import cablepose.smoothing.chain_kernels as CK
    import cablepose.smoothing.psd as P
    import cablepose.smoothing.window_chain as WC
    import cablepose.solvers.kernels as K
    import cablepose.solvers.leverage as L

    mods = (window_step, CK, WC, K, L, P)

    def versions():
        return {f"{mod.__name__}.{k}": len(v.signatures) for mod in mods for k, v in vars(mod).items()
                if isinstance(v, numba.core.registry.CPUDispatcher)}

    est = _serve(robot, ["--mode", "window", "--lag", "0.2"])
    est.warm_up()
    before = versions()
    n = 2300  # the first q update at 2 s, applied from 2.05 s
    for i in range(n):
        est.step(float(swing.t[i]), swing.measurements[i])
    w = est.window
    if w._psd_job is not None:
        w._psd_job[1].result()
        est.step(float(swing.t[n]), swing.measurements[n])
    w.close()
    assert [h[0] for h in w.psd_history] == [2.0]
    assert w.compiled_updates >= n - 1
    assert versions() == before
