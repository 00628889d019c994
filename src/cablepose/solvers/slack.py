"""Slack cables from the measured tensions (issue 21): the rule, the evidence, and what is dropped.

**The evidence.** The load cells' readings (``tau1..n``), through the stream the robot file
declares (``[tensions]``: offsets, delay d, a first-order filter of bandwidth f_c). A slack
event on a swinging platform is a snap of 10-30 ms, which a 4 Hz load cell smears over about
40 ms (its time constant): the compensation of
:func:`cablepose.models.tension_balance.tension_stream` (a central difference over
+-1/(8 f_c)) is tuned for the tension rows' noise and misses most snaps (recall 0.287 on the
swing). Here the filter is inverted exactly per sample instead (a first-order filter of a
signal held between samples, y_k = y_(k-1) + a_k (x_k - y_(k-1)), a_k = 1 - exp(-2 pi f_c
dt_k), so x_k = y_(k-1) + (y_k - y_(k-1)) / a_k), the result placed at the reading's time minus
the delay, averaged over ``RESOLUTION_S`` (10 ms: the shortest snap; one sample at 100 Hz, 10 at
1 kHz) and read at the row times. Its std: a reading std s gives
s sqrt((w - 1) + (1 - 1/a)^2 + 1/a^2) / w over w samples (the differences telescope), s / sqrt(w)
without a filter (2.9 N at 100 Hz and 2.8 N at 1 kHz for a 4 Hz cell of 0.5 N).

**The rule.** With the estimate x and its std s_x, and the threshold T (the robot file's
``slack_tension_n``, default half its ``tension_min_n``: 5 N on the prototype):

- *suspected slack*: x < ``SUSPECT_FACTOR`` T (7.5 N): the row is flagged ``slack:cable<i>``;
- *confident slack*: x + ``CONFIDENCE_Z`` s_x < T;
- *sustained slack*: suspected, and the same estimate averaged over ``SUSTAINED_S`` (0.1 s,
  centred; its std is 0.3 N for a 4 Hz cell at 100 Hz) is confidently below T: the cable's length
  and swivel are dropped (flags ``slack:l<i>;slack:sigma<i>``).

Why 1.5 T: at 100 Hz a 1-row snap between readings of 10 N reads 5-7 N after the stream's
sub-sample delay (the delayed reading mixes two samples); 1.5 T is the smallest factor with
recall >= 95% on the swing at 100 Hz (and 1 kHz), unfiltered and 4 Hz cells, 3 seeds
(``python experiments/physics_factors.py --slack-detect``). Why the readings are kept on
suspected and short slack: measured on the simulator's swing (elastic cables, winches locked),
the encoder's paid-out length exceeds the straight line by 0.22 mm (median) and at most 1.5 mm
during a snap, inside the length std (1-3.9 mm), and a cable slack for 30 ms cannot fall out of
line (g t^2 / 2 = 4 mm at mid-span, in the vertical plane that holds the swivel axis); dropping
them costs information (3.2-3.3% in position on the driven log with the old drop-everything
rule). A cable slack for 0.1 s or more can sag, so its readings are dropped there.

Evidence measured and not used: (a) the one-sided length residual (the excess above is below
the length noise); (b) the swivel's departure from the taut plane (a sag stays in that plane on
a vertical swivel axis; the simulator's slack swivels follow the chord); (d) the tension the
statics or the dynamics eliminate at the pose (the swing's accelerations make the statics
meaningless, and a 10-30 ms snap is beyond what accelerations from poses at 100 Hz resolve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cablepose.models.robot import Robot
from cablepose.models.tension_balance import tension_std

__all__ = ["SlackDetection", "detect_slack", "slack_tension_estimate", "SUSPECT_FACTOR", "CONFIDENCE_Z",
           "RESOLUTION_S", "SUSTAINED_S"]

#: suspected slack below this factor times the threshold (module docstring)
SUSPECT_FACTOR = 1.5
#: confident slack: the estimate this many stds below the threshold
CONFIDENCE_Z = 2.0
#: the estimate's time resolution (s): the shortest slack snap
RESOLUTION_S = 0.010
#: confident slack this long (s) or longer drops the cable's length and swivel
SUSTAINED_S = 0.1


@dataclass(frozen=True, eq=False)
class SlackDetection:
    """Per row and cable: the tension estimate (N) and its std, suspected and confident slack,
    and the readings to drop (sustained slack)."""

    tension_n: np.ndarray  # (N, n), NaN where no reading
    std_n: np.ndarray  # (N, n)
    suspected: np.ndarray  # (N, n) bool
    confident: np.ndarray  # (N, n) bool
    drop: np.ndarray  # (N, n) bool


def _box(x: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average over ``w`` samples (shorter at the ends)."""
    if w <= 1 or x.size < 2:
        return x
    c = np.concatenate([[0.0], np.cumsum(x)])
    k = np.arange(x.size)
    lo = np.clip(k - (w - 1) // 2, 0, x.size)
    hi = np.clip(k + w // 2 + 1, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def slack_tension_estimate(robot: Robot, t, tensions_raw_n, resolution_s: float = RESOLUTION_S):
    """(tension estimate (N, n) N at the row times ``t``, its std (N, n)) from the raw load-cell
    readings: offsets removed, the declared first-order filter inverted per sample, placed at the
    reading time minus the delay, averaged over ``resolution_s`` (module docstring). Per cable
    over its finite readings; a cable without readings stays NaN; the ends hold the nearest
    value. Inputs are not modified."""
    T = np.array(tensions_raw_n, dtype=float)
    if T.ndim == 1:
        T = T[None]
    N = T.shape[0]
    if T.shape[1] != robot.n_cables:
        raise ValueError(f"tensions: expected {robot.n_cables} columns (one per cable), got shape {T.shape}")
    t = 0.01 * np.arange(N) if t is None else np.asarray(t, dtype=float)
    if t.shape != (N,):
        raise ValueError(f"t: expected {N} sample times, got shape {t.shape}")
    s = tension_std(robot)
    if robot.tension_offsets_n is not None:
        T = T - np.asarray(robot.tension_offsets_n, dtype=float)
    d, fc = float(robot.tension_delay_s), float(robot.tension_filter_hz)
    est = np.full_like(T, np.nan)
    std = np.broadcast_to(s, T.shape).astype(float)
    for i in range(T.shape[1]):
        ok = np.flatnonzero(np.isfinite(T[:, i]))
        if not ok.size:
            continue
        ts, r = t[ok], T[ok, i]
        if ok.size < 2:
            est[:, i] = r[0]
            continue
        dt = float(np.median(np.diff(ts)))
        w = max(1, int(round(resolution_s / dt))) if dt > 0 else 1
        if fc > 0:
            a = -np.expm1(-2.0 * np.pi * fc * np.diff(ts))
            x = np.concatenate([[r[0]], r[:-1] + np.diff(r) / a])
            am = -np.expm1(-2.0 * np.pi * fc * dt)
            sx = s[i] * np.sqrt((w - 1) + (1.0 - 1.0 / am) ** 2 + 1.0 / am ** 2) / w
        else:
            x = r
            sx = s[i] / np.sqrt(w)
        est[:, i] = np.interp(t, ts - d, _box(x, w))
        std[:, i] = sx
    return est, std


def detect_slack(robot: Robot, t, tensions_raw_n, threshold_n: float | None = None,
                 sustained_s: float = SUSTAINED_S) -> SlackDetection:
    """The slack rule (module docstring) on the raw load-cell readings ``tensions_raw_n``
    (N, n) at the row times ``t`` (None: 100 Hz). ``threshold_n``: default the robot file's
    ``slack_tension_n``. ``sustained_s``: the window of the drop decision (at most
    ``RESOLUTION_S``: the confident rule, e.g. one row at a time). NaN readings (not measured)
    are never slack."""
    x, s = slack_tension_estimate(robot, t, tensions_raw_n)
    thr = robot.slack_tension_n if threshold_n is None else float(threshold_n)
    with np.errstate(invalid="ignore"):
        suspected = x < SUSPECT_FACTOR * thr
        confident = x + CONFIDENCE_Z * s < thr
        if sustained_s > RESOLUTION_S:
            xl, sl = slack_tension_estimate(robot, t, tensions_raw_n, resolution_s=sustained_s)
            drop = suspected & (xl + CONFIDENCE_Z * sl < thr)
        else:
            drop = confident
    return SlackDetection(x, s, suspected, confident, drop)
