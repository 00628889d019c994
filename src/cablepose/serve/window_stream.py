"""The fixed-lag window for ``cablepose serve --mode window``: one compiled call per packet.

:class:`StreamWindow` is :class:`cablepose.smoothing.window.SlidingWindow` (chain engine, WNOA
prior) whose per-sample update runs in one compiled call
(:func:`cablepose.smoothing.window_step.window_step`: prediction, status, fixed-lag update,
motion gate, marginalization, the newest state's covariance and fit). The factors, schedule and
rules are the window's, so its newest-state estimate equals ``SlidingWindow.add``'s to round-off
(``tests/test_window_stream.py``). What stays on the window's Python path: the first sample
(start priors, DK start), a restart after a failed update, user factors, and the random-walk
prior.

Two defaults bound the work of one packet (docs/serve.md, "The window"): only the newest
``relin_rows`` states are relinearized, and the periodic q updates after the first run on a
worker thread and take effect ``psd_delay_s`` later.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from cablepose.models.rotations import rotation_from_rpy
from cablepose.smoothing import window_step as ws
from cablepose.smoothing.window import STIFF_LIMIT, SlidingWindow, WindowUpdate, psd_from_evidence
from cablepose.solvers.termination import Status

__all__ = ["StreamWindow"]

_STATUS = (Status.SMOOTHED, Status.PRIOR_ONLY, Status.BRIDGED, Status.BRIDGED)  # by ws code
_I = ws.IST
_E = ws.EST
_NAN6 = np.full(6, np.nan)
_NAN66 = np.full((6, 6), np.nan)
_INF = math.inf
#: the interpreter's thread switch interval (s) while a q update runs on the worker thread: a
#: packet's thread waits at most about this long for the GIL the worker holds (CPython's default
#: 5 ms would be five control periods)
SWITCH_S = 1e-4
_POW2 = 1 << np.arange(63, dtype=np.int64)


class _Ring:
    """The window's deque of the last innovations (``SlidingWindow._innov``: append, clear,
    iteration oldest first) in two arrays the compiled step shares: values and (head, count)
    in the evidence state."""

    def __init__(self, n: int, est: np.ndarray):
        self.v = np.full(n, np.nan)
        self.est = est

    def append(self, x: float) -> None:
        n, h, c = self.v.size, int(self.est[_E["inn_head"]]), int(self.est[_E["inn_count"]])
        if c < n:
            self.v[(h + c) % n] = x
            self.est[_E["inn_count"]] = c + 1
        else:
            self.v[h] = x
            self.est[_E["inn_head"]] = (h + 1) % n

    def clear(self) -> None:
        self.est[_E["inn_head"]] = self.est[_E["inn_count"]] = 0

    def __len__(self) -> int:
        return int(self.est[_E["inn_count"]])

    def __iter__(self):
        n, h = self.v.size, int(self.est[_E["inn_head"]])
        return iter([float(self.v[(h + i) % n]) for i in range(len(self))])


class StreamWindow(SlidingWindow):
    """:class:`SlidingWindow` with the compiled per-sample update (module docstring).
    ``relin_rows``: only the newest this many states are relinearized (0: every state that moved,
    the window's rule). ``light``: set by the caller before :meth:`add` when the packet has
    little time: that update runs one Gauss-Newton cycle and relinearizes only the newest
    ``LIGHT_ROWS`` states. ``psd_delay_s``: the periodic q updates are computed on a worker
    thread and applied this long after they were due (None: every update at once, as the
    window); ``psd_first_delay_s``: the same for the first update (None: at once). An
    innovation alarm's update runs at once (the prior is too stiff for the motion now).
    ``psd_wait``: a sample arriving when a q update is due but not finished waits for it (the
    results then do not depend on the worker's speed); False (serve): it does not wait, the
    update applies at the first sample after it finished (counted in ``psd_late``).
    ``capacity``: rows held before the arrays grow (a growth copies the window: done at start,
    not on a packet)."""

    LIGHT_ROWS = 4

    def __init__(self, robot, lag_s: float = 0.2, *, relin_rows: int = 8,
                 psd_delay_s: float | None = 0.5, psd_first_delay_s: float | None = 0.05, psd_thread: bool = True,
                 psd_wait: bool = False, capacity: int = 2048, **kw):
        self.capacity = int(capacity)
        super().__init__(robot, lag_s, **kw)
        for name, v in (("psd_delay_s", psd_delay_s), ("psd_first_delay_s", psd_first_delay_s)):
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be None or a finite number >= 0, got {v}")
        self.psd_delay_s = None if psd_delay_s is None else float(psd_delay_s)
        self.psd_first_delay_s = None if psd_first_delay_s is None else float(psd_first_delay_s)
        self.psd_thread = bool(psd_thread)
        self._psd_job = None  # (t to apply at, future or result, alarm, t of the update) of the q update under way
        self._pool = None
        self._switch = None  # the switch interval to restore when the q update under way is applied
        self.psd_wait = bool(psd_wait)
        self.psd_waits = 0  # q updates not ready at their time that a sample waited for (psd_wait)
        self.psd_late = 0  # q updates not ready at their time, applied when ready (not psd_wait)
        self.relin_rows = int(relin_rows)
        if self.relin_rows < 0:
            raise ValueError(f"relin_rows: must be >= 0, got {relin_rows}")
        self.light = False
        self.fast = ws.available() and self.engine == "chain" and self.wnoa and self.user_factors is None
        self.q = np.ascontiguousarray(self.q, dtype=float)
        m = robot.n_channels
        self._ist = np.zeros(len(_I), dtype=np.int64)
        self._fout = np.empty(ws.N_FOUT)
        self._cov_key = None  # the key whose covariance is the last compiled update's (fout)
        self.cov_view = self._fout[18:54].reshape(6, 6)  # the newest state's covariance (the last compiled update)
        self.R_view = self._fout[0:9].reshape(3, 3)
        self.p_view = self._fout[9:12]
        # the q evidence (SlidingWindow._buf) as rows of arrays, and the innovation ring
        self._est = np.zeros(len(_E), dtype=np.int64)
        self._innov = _Ring(self.alarm_samples, self._est)
        self._buf = None
        self._evidence_alloc(16384)
        self._mask = np.ones(m, dtype=np.bool_) if self.mask is None else np.ascontiguousarray(self.mask)
        self._z = np.empty(m)
        self.X = np.empty(6)  # the last served estimate (fast path)
        self._Mlast = np.eye(4)
        self._gate = 0.0
        if self.fast:
            from cablepose.smoothing.window import _motion_gate_d2

            self._gate = _motion_gate_d2() if self.motion_gate else 0.0
            self._sigrow = np.ascontiguousarray(robot.channel_std, dtype=float)
            self._bufs = (np.eye(3), np.zeros(3), np.zeros(6), np.zeros((12, 12)), np.zeros(12))
            self._baseR, self._basep, self._baseW = np.eye(3), np.zeros(3), np.zeros(6)
            self._damp_info = 0.0 if self.damping_sigma is None else 1.0 / self.damping_sigma ** 2
        if self.psd_thread and self.psd_delay_s is not None:
            from concurrent.futures import ThreadPoolExecutor

            # started now (not at the first update): a thread start is not a packet's work
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cablepose-window-q")
            self._pool.submit(int).result()
        self.compiled_updates = 0
        self._fast_last = False  # the last sample took the compiled step

    # -- state -----------------------------------------------------------------------------
    @property
    def _last_psd_t(self):
        v = self._bfs[1]
        return None if v != v else float(v)

    @_last_psd_t.setter
    def _last_psd_t(self, v) -> None:
        if not hasattr(self, "_bfs"):
            self._bfs = np.array([np.nan, np.nan])  # the last estimate's time (the prediction's start), the last q update's
        self._bfs[1] = np.nan if v is None else float(v)

    def reset(self, initial=None) -> None:
        super().reset(initial)
        eng = self._smoother
        if self.engine == "chain" and eng.C < getattr(self, "capacity", 0):
            eng._alloc(self.capacity)  # empty: rows a = b = 0

    def _evidence_alloc(self, C: int) -> None:
        self._Bt = np.empty(C)
        self._BZ = np.empty((C, self.robot.n_channels))
        self._BX = np.empty((C, 6))
        self._Bkey = np.empty(C, dtype=np.int64)

    def _evidence_room(self) -> None:
        """Room for one more evidence row: the rows moved to the front, or (more than half full,
        or a q update reading them on the worker) copied into new arrays twice the size."""
        h, t = int(self._est[_E["head"]]), int(self._est[_E["tail"]])
        if t < self._Bt.size:
            return
        n = t - h
        old = (self._Bt, self._BZ, self._BX, self._Bkey)
        if 2 * n > self._Bt.size or self._psd_job is not None:
            self._evidence_alloc(max(self._Bt.size, 2 * n + 2))
        for dst, src in zip((self._Bt, self._BZ, self._BX, self._Bkey), old):
            dst[:n] = src[h:t]
        self._est[_E["head"]], self._est[_E["tail"]] = 0, n

    # -- samples ---------------------------------------------------------------------------
    def add(self, t: float, measurement) -> WindowUpdate:
        """:meth:`SlidingWindow.add` (the same rules for late, out-of-order and non-finite input),
        without the block machinery."""
        t = float(t)
        z = np.array(measurement, dtype=float).reshape(-1)
        if z.size != self.robot.n_channels:
            raise ValueError(f"measurement: expected {self.robot.n_channels} values in channel order, got {z.size}")
        code = self._fast_step(t, z)
        if code is None:
            return self._add_general(t, z)
        if isinstance(code, WindowUpdate):  # a failed update and the restart
            return code
        return WindowUpdate(t, self._next_key - 1, self.X.copy(), _STATUS[code], self._note(code))

    def serve(self, t: float, z: np.ndarray):
        """One packet (``cablepose serve``): ``z`` a float (m,) array in channel order (not
        modified). Returns (status or None when the sample is rejected, message, xyz_rpy (6,),
        covariance (6, 6), R (3, 3), p (3,)); the arrays are views of this window's buffers, valid
        until the next sample (copy to keep)."""
        code = self._fast_step(t, z) if z.dtype == np.float64 and z.flags.c_contiguous else None
        if code is None:
            u = self._add_general(t, np.array(z, dtype=float).reshape(-1))
        elif isinstance(code, WindowUpdate):  # a failed update and the restart
            u = code
        else:
            msg = "" if code == ws.SMOOTHED and not self._ist[_I["inf"]] else self._note(code)
            return _STATUS[code], msg, self.X, self.cov_view, self.R_view, self.p_view
        if u.key is None:
            return None, u.message, _NAN6, _NAN66, None, None
        X = np.asarray(u.xyz_rpy, dtype=float)
        try:
            cov = self.covariance(u.key)
        except Exception:  # noqa: BLE001 - a missing marginal is a NaN std, not a dead server
            cov = _NAN66
        return u.status, u.message, X, cov, rotation_from_rpy(X[3:][None])[0], X[:3]

    def used_bits(self, z: np.ndarray) -> int:
        """Bit mask of the finite readings of the last sample's ``z`` (the compiled step counts them)."""
        if self._fast_last:
            return int(self._ist[_I["used_bits"]])
        return int(_POW2[: z.size] @ np.isfinite(z))

    def _add_general(self, t: float, z: np.ndarray) -> WindowUpdate:
        """The window's own path (the start, a restart, rejected input)."""
        self._fast_last = False
        if not math.isfinite(t):
            return WindowUpdate(t, None, _NAN6.copy(), Status.REJECTED, "time is not finite")
        if self._last_t is not None and t <= self._last_t:
            return WindowUpdate(t, None, _NAN6.copy(), Status.REJECTED,
                                f"out of order: t = {t!r} s is not after the last sample's {self._last_t!r} s")
        if self._psd_job is not None:
            self._apply_psd(t)
        if self.mask is not None:
            z[~self.mask] = np.nan
        msg = ""
        inf = np.isinf(z)
        if inf.any():
            msg = "infinite reading(s) dropped"
            z[inf] = np.nan
        u = self._add_one(t, z, msg)
        if u.key is not None:
            self._last_t = u.t
            if self.adapt:
                self._adapt_psd(u.t, z, u.xyz_rpy, u.key)
        return u

    def _note(self, code: int) -> str:
        note = ""
        if code == ws.BRIDGED_NONE:
            note = "no measurement: pose from the motion prior"
        elif code == ws.BRIDGED_INVALID:
            note = "measurement dropped: the model is invalid at the predicted pose"
        elif code == ws.PRIOR_ONLY:
            nu = int(self._ist[_I["n_used"]])
            note = (f"prior_only: {nu} residual(s) cannot determine the pose" if nu < 6 else
                    f"prior_only: rank deficient (condition {self._fout[ws.FOUT['cond']]:.3g})")
        first = "infinite reading(s) dropped" if self._ist[_I["inf"]] else ""
        return "; ".join(m for m in (first, note) if m)

    def _fast_step(self, t: float, z: np.ndarray):
        """The compiled update of one sample (``ws.stream_step``) when it applies (a sample after
        the start, in order, the chain engine with the WNOA prior); returns its status code, or
        None (the window's path then takes the sample). A failed update restarts the window from
        its last estimate (SlidingWindow._add_one) and returns that sample's WindowUpdate."""
        lt = self._last_t
        eng = self._smoother
        if not (self.fast and self._prev is not None and lt is not None and lt < t < _INF and eng.n
                and not eng._pending and z.size == self.robot.n_channels):
            return None
        if self._psd_job is not None:
            self._apply_psd(t)
        if eng.b + 1 > eng.C:
            eng._make_room(1)
        pr = eng.prior
        bufs = self._bufs
        if pr[0] is not bufs[0]:
            for dst, src in zip(bufs, pr):
                dst[...] = src
            eng.prior = bufs
        prev = self._prev
        if prev[2] is not self._Mlast:  # the last sample took the window's path
            M = prev[2]
            self._Mlast[...] = M
            self._baseR[...] = M[:3, :3]
            self._basep[...] = M[:3, 3]
            self._baseW[...] = prev[3]
            self._bfs[0] = prev[1]
        if self._est[_E["tail"]] >= self._Bt.size:
            self._evidence_room()
        ist, fout = self._ist, self._fout
        a0, b0 = eng.a, eng.b
        ist[0], ist[1], ist[2], ist[3] = a0, b0, eng._exact_from, eng.relinearized
        key = self._next_key
        light = self.light
        err = ws.stream_step(
            t, z, self._mask, self._z, self.q, self.lag_s, self.prior.min_dt_s, STIFF_LIMIT, self.max_condition,
            self._damp_info, self._gate, eng.relinearize_tol, 1 if light else eng.max_iterations, eng.min_pivot,
            eng.wildfire, self.LIGHT_ROWS if light else self.relin_rows, self._sigrow, eng.is_angle, eng.loss_code,
            eng.loss_threshold, eng.geometry, eng.t, eng.Rl, eng.pl, eng.Wl, eng.delta, eng.Z, eng.damp, eng.link,
            eng.dt, eng.Dm, eng.gm, eng.Hw, eng.gw, eng.L, eng.Mt, eng.g, eng.y, *bufs, self._baseR, self._basep,
            self._baseW, self._bfs, ist, fout, self.X, self._Mlast, key, self.adapt, self._innov.v, self._est,
            self._Bt, self._BZ, self._BX, self._Bkey, self.psd_history_s,
            self.psd_update_s if self.psd_history else min(self.psd_update_s, 2.0), self.alarm_chi2,
            self.alarm_samples)
        eng.b = int(ist[1])
        eng._exact_from = int(ist[2])
        eng.relinearized = int(ist[3])
        eng.iterations = int(ist[4])
        eng._marg = None
        if err:
            self._cov_key = None
            if err == ws.ERR_PIVOT:
                k = int(ist[_I["error_row"]])
                msg = (f"Indeterminate linear system: at sample {eng.key0 + k - a0} of the window (pivot ratio "
                       f"{fout[ws.FOUT['ratio']]:.3g}): a direction of the states up to it is constrained by no factor")
            else:
                msg = "the window's Gauss-Newton step is not finite"
            eng._recover(b0)
            self._fast_last = False
            u = self._restart(t, self._z.copy(), RuntimeError(msg))
            if u.key is not None:
                self._last_t = u.t
                if self.adapt:
                    self._adapt_psd(u.t, self._z.copy(), u.xyz_rpy, u.key)
            return u
        left = int(ist[5])
        if left:
            eng.a = int(ist[0])
            eng.key0 += left
        if ist[9]:
            eng.last_breaks = [key]
            self.breaks.add(key)
        elif eng.last_breaks:
            eng.last_breaks = []
        self._next_key = key + 1
        self._prev = (key, t, self._Mlast, self._baseW)
        self._cov_key = key
        self._last_t = t
        self.compiled_updates += 1
        self._fast_last = True
        psd = int(ist[_I["psd"]])
        if psd:
            self._psd_decide(t, psd)
        return int(ist[_I["status"]])

    def _restart(self, t: float, z: np.ndarray, exc: Exception) -> WindowUpdate:
        """SlidingWindow._add_one's recovery after a failed update: restart from the last good state."""
        self.restarts += 1
        last = self._prev[2] if self._prev is not None else self._guess
        self.reset(np.array(last, dtype=float) if isinstance(last, np.ndarray) else last)
        try:
            return self._add_block([t], z[None], [f"smoother restarted after a fault ({type(exc).__name__}: {exc})"])[0]
        except Exception as exc2:
            self.reset(last)
            return WindowUpdate(t, None, _NAN6.copy(), Status.SOLVER_ERROR, f"{type(exc2).__name__}: {exc2}")

    def _add_block_chain(self, ts, Z, msgs) -> list[WindowUpdate]:
        self._cov_key = None
        return super()._add_block_chain(ts, Z, msgs)

    def covariance(self, key: int) -> np.ndarray:
        if self._cov_key is not None and self._cov_key == key:
            return self.cov_view.copy()
        return super().covariance(key)

    # -- the noise level from the data -----------------------------------------------------
    def _adapt_psd(self, t: float, z: np.ndarray, xyz_rpy: np.ndarray, key: int | None = None) -> None:
        """SlidingWindow._adapt_psd on the evidence arrays (after a sample the window's path
        took: its innovation is in the ring already)."""
        if self._est[_E["tail"]] >= self._Bt.size:
            self._evidence_room()
        code = ws.evidence_push(t, np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(xyz_rpy, dtype=float),
                                -1 if key is None else int(key), False, np.nan, self._innov.v, self._est,
                                self._bfs[1:], self._Bt, self._BZ, self._BX, self._Bkey, self.psd_history_s,
                                self.psd_update_s if self.psd_history else min(self.psd_update_s, 2.0),
                                self.alarm_chi2, self.alarm_samples)
        if code:
            self._psd_decide(t, code)

    def _psd_decide(self, t: float, code: int) -> None:
        if code & ws.PSD_ASK:  # within round-off of the limit: numpy's mean, as the window
            inn = np.array([c for c in self._innov if np.isfinite(c)])
            alarm = bool(inn.size == self.alarm_samples and inn.mean() > self.alarm_chi2)
        else:
            alarm = bool(code & ws.PSD_ALARM)
        if alarm or code & ws.PSD_DUE:
            self._update_psd(t, alarm)

    def _evidence(self, t: float, alarm: bool):
        """The rows SlidingWindow._update_psd takes (all; after an alarm the last second's, at
        least 50): views (t, Z, X, key) of the evidence arrays (never written again in place)."""
        h, e = int(self._est[_E["head"]]), int(self._est[_E["tail"]])
        if alarm:
            i0 = h + int(np.searchsorted(self._Bt[h:e], t - 1.0, side="left"))
            h = i0 if e - i0 >= 50 else max(h, e - 50)
        return self._Bt[h:e], self._BZ[h:e], self._BX[h:e], self._Bkey[h:e]

    def _update_psd(self, t: float, alarm: bool) -> None:
        """SlidingWindow._update_psd (the same evidence, rule and q). With ``psd_delay_s`` (the
        serve default) the periodic updates are computed on the worker thread and applied
        ``psd_delay_s`` later (at the first sample at or after that time), so no packet pays for
        their 10 s of evidence; the first update (2 s of evidence) likewise, applied
        ``psd_first_delay_s`` later (None: at once). An innovation alarm's update (1 s of
        evidence: the motion changed) runs at once, as in the window, and supersedes a periodic
        update under way; otherwise one update at a time."""
        delay = None
        if self.psd_delay_s is not None and not alarm:
            delay = self.psd_first_delay_s if not self.psd_history else self.psd_delay_s
        if self._psd_job is not None:
            if not alarm:
                return
            self._psd_job = None  # a periodic update under way is superseded (its result is not used)
            self._restore_switch()
        tt, Z, X0, keys = self._evidence(t, alarm)
        breaks = np.array(sorted(self.breaks), dtype=np.int64) if self.breaks else None
        self._last_psd_t = t
        args = (self.robot, tt, Z, X0, keys, breaks, self.min_psd, np.array(self.q, dtype=float), alarm)
        if delay is None:
            self._psd_apply(_psd_job(*args), alarm, t)
            return
        if self._pool is not None:
            if self._switch is None:
                self._switch = sys.getswitchinterval()
                sys.setswitchinterval(min(self._switch, SWITCH_S))
            job = self._pool.submit(_psd_job, *args)
        else:
            job = _psd_job(*args)
        self._psd_job = (t + delay, job, alarm, t)

    def _apply_psd(self, t: float) -> None:
        t_apply, job, alarm, t_job = self._psd_job
        if t < t_apply - 1e-12:
            return
        if not isinstance(job, np.ndarray) and job is not None:
            if not job.done():
                if not self.psd_wait:  # never a packet's wait: applied at the first sample after it is ready
                    if t_apply > -_INF:
                        self.psd_late += 1
                        self._psd_job = (-_INF, job, alarm, t_job)
                    return
                self.psd_waits += 1
            job = job.result()
        self._psd_job = None
        self._restore_switch()
        self._psd_apply(job, alarm, t_job)

    def _restore_switch(self) -> None:
        if self._switch is not None:
            sys.setswitchinterval(self._switch)
            self._switch = None

    def _psd_apply(self, q, alarm: bool, t_job: float) -> None:
        if q is None:  # too few solved samples: keep q
            return
        if alarm:
            self._innov.clear()
        self.q = np.ascontiguousarray(q, dtype=float)
        self.psd_history.append((t_job, self.q.copy(), "innovation alarm" if alarm else "periodic"))

    def close(self) -> None:
        """Stop the q worker thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._restore_switch()


def _psd_job(robot, tt, Z, X0, keys, breaks, min_psd, q_now, alarm):
    """One q update from evidence rows (the worker thread's job; copies nothing it is given)."""
    after = np.isin(keys, breaks) if breaks is not None else None
    return psd_from_evidence(robot, tt, Z, X0, after, min_psd, q_now, alarm)
