"""Simulated load-cell readings of the cable tensions (issue 21).

The robot file's ``[tensions]`` table declares the load-cell stream the estimator assumes
(:func:`cablepose.models.tension_balance.tension_stream` undoes it); the simulator draws the
readings from the same declaration, so a simulated log has what a real one has:

    reading(t) = y(t - delay) + offset + noise,    y' = 2 pi f_c (tau - y)  (first-order filter)

with white Gaussian noise of the declared std, seeded by the run's seed. Without a ``[tensions]``
table, or without an error configuration (``errors=None`` or one with no error models), the log's
tensions are the true ones (as before). The true tensions are then written as ``gt_tau1..n``.
"""

from __future__ import annotations

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.tension_balance import tension_std

__all__ = ["tension_readings", "tension_stream_metadata"]


def _filtered(t: np.ndarray, x: np.ndarray, fc: float) -> np.ndarray:
    """First-order low-pass of bandwidth ``fc`` (Hz) over samples at times ``t`` (exact for a
    signal held between samples); NaN samples hold the filter's state."""
    y = np.empty_like(x)
    a = 1.0 - np.exp(-2.0 * np.pi * fc * np.diff(t, prepend=t[0]))
    first = np.flatnonzero(np.isfinite(x))
    state = x[first[0]] if first.size else np.nan
    for k in range(x.size):
        if np.isfinite(x[k]):
            state = state + a[k] * (x[k] - state)
        y[k] = state
    return y


def tension_readings(robot: Robot, t, tensions_n, errors, seed: int = 0) -> np.ndarray | None:
    """(N, n) load-cell readings of the true ``tensions_n`` at the row times ``t``, or None when
    the robot file declares no ``[tensions]`` table or ``errors`` holds no error model (module
    docstring)."""
    if robot.tension_std_n is None or errors is None or not getattr(errors, "models", ()):
        return None
    t = np.asarray(t, dtype=float)
    tau = np.asarray(tensions_n, dtype=float)
    out = np.array(tau, dtype=float)
    fc, d = float(robot.tension_filter_hz), float(robot.tension_delay_s)
    for i in range(tau.shape[1]):
        y = _filtered(t, tau[:, i], fc) if fc > 0 else tau[:, i]
        if d > 0 and t.size > 1:
            ok = np.isfinite(y)
            y = np.interp(t - d, t[ok], y[ok]) if ok.sum() > 1 else y
        out[:, i] = y
    if robot.tension_offsets_n is not None:
        out = out + np.asarray(robot.tension_offsets_n, dtype=float)
    rng = np.random.default_rng([int(seed), 21])
    return out + rng.standard_normal(out.shape) * tension_std(robot)


def tension_stream_metadata(robot: Robot) -> dict:
    """The simulated load-cell stream (JSON-ready) for a log's metadata."""
    return {"std_n": tension_std(robot).tolist(), "filter_hz": float(robot.tension_filter_hz),
            "delay_s": float(robot.tension_delay_s),
            "offsets_n": None if robot.tension_offsets_n is None else np.asarray(robot.tension_offsets_n).tolist(),
            "convention": "reading = first-order filter(tension)(t - delay) + offset + white noise (std)"}
