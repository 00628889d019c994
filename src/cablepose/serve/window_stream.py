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
from collections import deque
from types import SimpleNamespace

import numpy as np

from cablepose.models.rotations import rpy_from_rotation
from cablepose.smoothing import window_step as ws
from cablepose.smoothing.window import STIFF_LIMIT, SlidingWindow, WindowUpdate
from cablepose.solvers.termination import Status

__all__ = ["StreamWindow"]

_STATUS = {ws.SMOOTHED: Status.SMOOTHED, ws.PRIOR_ONLY: Status.PRIOR_ONLY, ws.BRIDGED_NONE: Status.BRIDGED,
           ws.BRIDGED_INVALID: Status.BRIDGED}
_I = ws.IST
_NAN6 = np.full(6, np.nan)


class StreamWindow(SlidingWindow):
    """:class:`SlidingWindow` with the compiled per-sample update (module docstring).
    ``relin_rows``: only the newest this many states are relinearized (0: every state that moved,
    the window's rule). ``light``: set by the caller before :meth:`add` when the packet has
    little time: that update runs one Gauss-Newton cycle and relinearizes only the newest
    ``LIGHT_ROWS`` states."""

    LIGHT_ROWS = 4

    def __init__(self, robot, lag_s: float = 0.2, *, relin_rows: int = 8,
                 psd_delay_s: float | None = 0.5, psd_thread: bool = True, **kw):
        super().__init__(robot, lag_s, **kw)
        if psd_delay_s is not None and not (math.isfinite(psd_delay_s) and psd_delay_s >= 0):
            raise ValueError(f"psd_delay_s: must be None or a finite number >= 0, got {psd_delay_s}")
        self.psd_delay_s = None if psd_delay_s is None else float(psd_delay_s)
        self.psd_thread = bool(psd_thread)
        self._psd_job = None  # (t to apply at, future or shadow, alarm) of the q update under way
        self._pool = None
        self.psd_waits = 0  # q updates not ready at their time (the packet waited for them)
        self.relin_rows = int(relin_rows)
        if self.relin_rows < 0:
            raise ValueError(f"relin_rows: must be >= 0, got {relin_rows}")
        self.light = False
        self.fast = ws.available() and self.engine == "chain" and self.wnoa and self.user_factors is None
        self._ist = np.zeros(len(_I), dtype=np.int64)
        self._fout = np.empty(ws.N_FOUT)
        self._cov = None  # the newest state's covariance from the last compiled update (key, (6, 6))
        self._gate = 0.0
        if self.fast:
            from cablepose.smoothing.window import _motion_gate_d2

            self._gate = _motion_gate_d2() if self.motion_gate else 0.0
            self._sigrow = np.ascontiguousarray(robot.channel_std, dtype=float)
            self._bufs = (np.eye(3), np.zeros(3), np.zeros(6), np.zeros((12, 12)), np.zeros(12))
        self.compiled_updates = 0

    def add(self, t: float, measurement) -> WindowUpdate:
        """:meth:`SlidingWindow.add` (the same rules for late, out-of-order and non-finite input),
        without the block machinery."""
        t = float(t)
        z = np.array(measurement, dtype=float).reshape(-1)
        if z.size != self.robot.n_channels:
            raise ValueError(f"measurement: expected {self.robot.n_channels} values in channel order, got {z.size}")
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

    def _update_psd(self, t: float, alarm: bool) -> None:
        """SlidingWindow._update_psd (the same evidence, rule and q). The periodic updates after
        the first are computed on a worker thread and applied ``psd_delay_s`` later (at the first
        sample at or after t + psd_delay_s), so no packet pays for their 10 s of evidence; the
        first update and an innovation alarm's (2 s and 1 s of evidence, and the large changes of
        q) run at once, as in the window. ``psd_delay_s`` None: every update at once."""
        if self.psd_delay_s is None or alarm or not self.psd_history:
            if self._psd_job is not None:  # a periodic update under way is superseded
                self._psd_job = None
            return super()._update_psd(t, alarm)
        if self._psd_job is not None:  # one update at a time
            return
        self._last_psd_t = t
        shadow = SimpleNamespace(_buf=list(self._buf), breaks=set(self.breaks), robot=self.robot, _last_psd_t=None,
                                 min_psd=self.min_psd, q=np.array(self.q, dtype=float), _innov=deque(), psd_history=[])
        if self.psd_thread:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cablepose-window-q")
            job = self._pool.submit(SlidingWindow._update_psd, shadow, t, alarm)
        else:
            SlidingWindow._update_psd(shadow, t, alarm)
            job = None
        self._psd_job = (t + self.psd_delay_s, job, shadow, alarm)

    def _apply_psd(self, t: float) -> None:
        t_apply, job, shadow, alarm = self._psd_job
        if t < t_apply - 1e-12:
            return
        if job is not None:
            if not job.done():
                self.psd_waits += 1
            job.result()
        self._psd_job = None
        if shadow.psd_history:
            self.q = shadow.q
            if alarm:
                self._innov.clear()
            self.psd_history.append(shadow.psd_history[-1])

    def close(self) -> None:
        """Stop the q worker thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def covariance(self, key: int) -> np.ndarray:
        if self._cov is not None and self._cov[0] == key:
            return self._cov[1].copy()
        return super().covariance(key)

    def _add_block_chain(self, ts, Z, msgs) -> list[WindowUpdate]:
        eng = self._smoother
        if not (self.fast and len(ts) == 1 and self._prev is not None and eng.n and not eng._pending):
            self._cov = None
            return super()._add_block_chain(ts, Z, msgs)
        t = float(ts[0])
        z = np.ascontiguousarray(Z[0], dtype=float)
        eng._make_room(1)
        pr = eng.prior
        bufs = self._bufs
        if pr[0] is not bufs[0]:
            for dst, src in zip(bufs, pr):
                dst[...] = src
            eng.prior = bufs
        ist, fout = self._ist, self._fout
        a0, b0 = eng.a, eng.b
        ist[_I["a"]], ist[_I["b"]], ist[_I["exact_from"]] = a0, b0, eng._exact_from
        ist[_I["relinearized"]] = eng.relinearized
        _k, bt, M, bW = self._prev
        damp_info = 0.0 if self.damping_sigma is None else 1.0 / self.damping_sigma ** 2
        err = ws.window_step(
            t, z, np.ascontiguousarray(self.q, dtype=float), self.lag_s, self.prior.min_dt_s, STIFF_LIMIT,
            self.max_condition, damp_info, self._gate, eng.relinearize_tol, 1 if self.light else eng.max_iterations,
            eng.min_pivot, eng.wildfire, self.LIGHT_ROWS if self.light else self.relin_rows, self._sigrow, eng.is_angle, eng.loss_code, eng.loss_threshold, eng.geometry, eng.t, eng.Rl,
            eng.pl, eng.Wl, eng.delta, eng.Z, eng.damp, eng.link, eng.dt, eng.Dm, eng.gm, eng.Hw, eng.gw, eng.L, eng.Mt,
            eng.g, eng.y, *bufs, np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3]),
            np.ascontiguousarray(bW, dtype=float), float(bt), ist, fout)
        eng.b = int(ist[_I["b"]])
        eng._exact_from = int(ist[_I["exact_from"]])
        eng.relinearized = int(ist[_I["relinearized"]])
        eng.iterations = int(ist[_I["iterations"]])
        eng._marg = None
        key = self._next_key
        if err:
            self._cov = None
            if err == ws.ERR_PIVOT:
                k = int(ist[_I["error_row"]])
                msg = (f"Indeterminate linear system: at sample {eng.key0 + k - a0} of the window (pivot ratio "
                       f"{fout[ws.FOUT['ratio']]:.3g}): a direction of the states up to it is constrained by no factor")
            else:
                msg = "the window's Gauss-Newton step is not finite"
            eng._recover(b0)
            raise RuntimeError(msg)
        left = int(ist[_I["left"]])
        if left:
            eng.a = int(ist[_I["a"]])
            eng.key0 += left
        eng.last_breaks = [key] if ist[_I["broke"]] else []
        self.breaks.update(eng.last_breaks)
        self._next_key += 1
        Re = fout[0:9].reshape(3, 3).copy()
        pe = fout[9:12].copy()
        Mlast = np.eye(4)
        Mlast[:3, :3], Mlast[:3, 3] = Re, pe
        self._prev = (key, t, Mlast, fout[12:18].copy())
        self._cov = (key, fout[18:54].reshape(6, 6)[:6, :6].copy())
        code = int(ist[_I["status"]])
        status = _STATUS[code]
        keep = bool(ist[_I["kept"]])
        self._innov.append(float(fout[54]) if keep else np.nan)
        if code == ws.BRIDGED_NONE:
            note = "no measurement: pose from the motion prior"
        elif code == ws.BRIDGED_INVALID:
            note = "measurement dropped: the model is invalid at the predicted pose"
        elif code == ws.PRIOR_ONLY:
            nu = int(ist[_I["n_used"]])
            note = (f"prior_only: {nu} residual(s) cannot determine the pose" if nu < 6 else
                    f"prior_only: rank deficient (condition {fout[ws.FOUT['cond']]:.3g})")
        else:
            note = ""
        self.compiled_updates += 1
        X = np.concatenate([pe, rpy_from_rotation(Re[None])[0]])
        message = "; ".join(m for m in (msgs[0], note) if m)
        return [WindowUpdate(t, key, X, status, message)]
