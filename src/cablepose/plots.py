"""PNG plots of simulated runs and estimates (matplotlib, no screen needed).

Public functions (each writes a PNG and returns its path; every axis is labelled with units):

- :func:`plot_estimate` (``cablepose estimate --plot``, ``cablepose evaluate --plot``): the six
  pose coordinates against the truth with +-3 std bands, position and orientation errors on a
  log scale, the residuals, and a status strip (solved, flagged, prior, poorly determined,
  implausible, failed); :func:`plot_evaluation` draws an evaluation report.
- :func:`plot_simulation` (``cablepose simulate --plot``): the 3D path, orientation and tensions
  over time; with ``measurements`` also every measured channel beside its true value, and the
  samples with a slack cable marked.
- :func:`plot_estimate_errors`: position and orientation errors over time of several estimators.

Long runs are decimated to at most 20,000 points per line for drawing.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_simulation", "plot_estimate", "plot_evaluation", "plot_estimate_errors", "STATUS_COLORS"]

#: Colours of the status strip.
#: Status-strip classes: solved (ok, no flag), solved with a flag, pose from the motion prior
#: (bridged, prior_only), pose kept but poorly determined, implausible (NaN pose), other failures.
STATUS_COLORS = {"solved": "#2ca02c", "flagged": "#ff7f0e", "prior": "#1f77b4", "poorly determined": "#9467bd",
                 "implausible": "#8c564b", "failed": "#d62728"}


def _decimate(n: int, max_points: int = 20000) -> slice:
    return slice(None, None, max(1, n // max_points))


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from cablepose.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def plot_simulation(t, truth, tensions_n, path, tension_bounds_n=None, title="simulated run", measurements=None,
                    clean=None, channel_names=None) -> Path:
    """3D path, orientation (deg) and tensions (N) over time. With ``measurements`` (N, m) and
    ``clean`` (N, m, the channels' true values) a second row of panels shows each measured
    channel group (lengths in m, swivel and attitude angles in deg) beside the truth. Samples
    with a slack cable (tension <= 0) are marked on every time axis."""
    t = np.asarray(t)
    s = _decimate(t.size)
    tensions_n = np.asarray(tensions_n, dtype=float)
    slack_all = (tensions_n <= 0).any(axis=1) if tensions_n.size else np.zeros(t.size, dtype=bool)
    slack = np.zeros_like(slack_all)
    slack[s] = slack_all[s]  # drawn on the decimated samples only
    with_meas = measurements is not None and clean is not None and channel_names is not None
    fig = plt.figure(figsize=(14, 12 if with_meas else 8))
    rows = 4 if with_meas else 2
    ax = fig.add_subplot(rows, 2, (1, 3), projection="3d")
    ax.plot(truth[s, 0], truth[s, 1], truth[s, 2], lw=0.8, label="true path")
    if slack.any():
        ax.scatter(truth[slack, 0], truth[slack, 1], truth[slack, 2], s=4, color="r",
                   label=f"slack cable ({int(slack_all.sum())} samples)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)

    def mark_slack(a):
        if slack.any():
            a.plot(t[slack], np.full(int(slack.sum()), a.get_ylim()[0]), "|", color="r", ms=6, label="slack cable")

    ax2 = fig.add_subplot(rows, 2, 2)
    for k, name in enumerate(("roll", "pitch", "yaw")):
        ax2.plot(t[s], np.rad2deg(truth[s, 3 + k]), lw=0.8, label=f"true {name}")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("angle [deg]")
    mark_slack(ax2)
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    ax3 = fig.add_subplot(rows, 2, 4, sharex=ax2)
    for i in range(tensions_n.shape[1]):
        ax3.plot(t[s], tensions_n[s, i], lw=0.8, label=f"tau{i + 1}")
    if tension_bounds_n is not None:
        for k, b in enumerate(tension_bounds_n):
            ax3.axhline(b, color="k", ls="--", lw=0.8, label="tension limits" if k == 0 else None)
    mark_slack(ax3)
    ax3.set_xlabel("t [s]")
    ax3.set_ylabel("tension [N]")
    ax3.legend(loc="upper right", ncol=3, fontsize=8)
    ax3.grid(alpha=0.3)
    if with_meas:
        names = list(channel_names)
        M, C = np.asarray(measurements, dtype=float), np.asarray(clean, dtype=float)
        groups = [("cable lengths", [j for j, c in enumerate(names) if c.startswith("l")], 1.0, "length [m]"),
                  ("swivel angles", [j for j, c in enumerate(names) if c.startswith("sigma")], 180 / np.pi, "angle [deg]"),
                  ("attitude (AHRS)", [j for j, c in enumerate(names) if c in ("roll", "pitch", "yaw")], 180 / np.pi,
                   "angle [deg]")]
        for g, (label, idx, scale, ylab) in enumerate(groups):
            a = fig.add_subplot(rows, 2, 5 + g if g < 2 else 7, sharex=ax2)
            for n_, j in enumerate(idx):
                color = f"C{n_}"
                a.plot(t[s], scale * M[s, j], ".", ms=1.5, color=color, alpha=0.5, label=f"measured {names[j]}")
                a.plot(t[s], scale * C[s, j], "-", lw=0.8, color=color, label=f"true {names[j]}")
            a.set_title(f"{label}: measured (dots) and true (lines)", fontsize=9)
            a.set_xlabel("t [s]")
            a.set_ylabel(ylab)
            mark_slack(a)
            a.legend(loc="upper right", ncol=4, fontsize=6)
            a.grid(alpha=0.3)
        a = fig.add_subplot(rows, 2, 8, sharex=ax2)
        err = M - C
        for j in (k for _, ids, _, _ in groups for k in ids):
            scale = 1000.0 if names[j].startswith("l") else 180 / np.pi
            a.plot(t[s], scale * err[s, j], lw=0.5, label=names[j])
        a.set_title("measurement errors (measured - true)", fontsize=9)
        a.set_xlabel("t [s]")
        a.set_ylabel("error [mm | deg]")
        a.legend(loc="upper right", ncol=6, fontsize=6)
        a.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _status_classes(frame) -> dict[str, np.ndarray]:
    from cablepose.solvers.termination import SUCCESS, Status

    status = frame["status"].astype(str).to_numpy()
    solved = np.isin(status, [s.value for s in SUCCESS])
    prior = np.isin(status, [Status.BRIDGED.value, Status.PRIOR_ONLY.value])
    poor = status == Status.POORLY_DETERMINED.value
    implausible = status == Status.IMPLAUSIBLE.value
    flags = frame["flags"].fillna("").astype(str).to_numpy() if "flags" in frame.columns else np.full(len(frame), "")
    flagged = solved & (flags != "")
    return {"solved": solved & ~flagged, "flagged": flagged, "prior": prior, "poorly determined": poor,
            "implausible": implausible, "failed": ~(solved | prior | poor | implausible)}


def _status_strip(ax, t, frame) -> None:
    classes = _status_classes(frame)
    dt = np.median(np.diff(t)) if t.size > 1 else 1.0
    for row, (name, mask) in enumerate(classes.items()):
        if mask.any():  # runs of consecutive rows as bars (fast for long logs)
            edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
            starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
            ax.broken_barh([(t[a] - dt / 2, t[b] - t[a] + dt) for a, b in zip(starts, ends)], (row, 1.0),
                           color=STATUS_COLORS[name])
    ax.set_yticks(np.arange(len(classes)) + 0.5, [f"{k} ({int(v.sum())})" for k, v in classes.items()], fontsize=7)
    ax.set_ylim(0, len(classes))
    ax.set_ylabel("status")
    ax.set_xlabel("t [s]")
    ax.set_title("status per row", fontsize=9)


def _residual_panels(fig, gs_row, t, s, frame) -> None:
    """Residuals in three panels (lengths mm, swivels deg, attitude deg), one colour per channel."""
    groups = (("lengths", "mm", 1000.0, lambda n: n.startswith("l")),
              ("swivel angles", "deg", 180 / np.pi, lambda n: n.startswith("sigma")),
              ("attitude", "deg", 180 / np.pi, lambda n: n in ("roll", "pitch", "yaw")))
    rcols = [c for c in frame.columns if c.startswith("r_")]
    sub = gs_row.subgridspec(1, 3, wspace=0.25)
    for j, (label, unit, scale, member) in enumerate(groups):
        a = fig.add_subplot(sub[0, j])
        cols = [c for c in rcols if member(c[2:])]
        colors = plt.get_cmap("tab10")(np.arange(max(len(cols), 1)) % 10)
        for c, col in zip(cols, colors):
            a.plot(t[s], scale * frame[c].to_numpy(dtype=float)[s], lw=0.5, color=col, label=c[2:])
        a.set_title(f"residuals: {label} [{unit}]", fontsize=9)
        a.set_ylabel(f"residual [{unit}]")
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        if cols:
            a.legend(loc="upper right", ncol=len(cols), fontsize=6)


def plot_estimate(frame, path, truth=None, title="estimate") -> Path:
    """Estimate table ``frame`` against ``truth`` (N, 6, optional): per coordinate the estimate
    with its +-3 std band and the truth; position (cm) and orientation (deg) errors on a log
    scale; the residuals (lengths mm, swivels and attitude deg, one panel each); a status strip
    (solved, flagged, prior, poorly determined, implausible, failed)."""
    from cablepose.io.estimates import pose_errors

    t = frame["t"].to_numpy(dtype=float)
    s = _decimate(t.size)
    names = ("x", "y", "z", "roll", "pitch", "yaw")
    X = frame[list(names)].to_numpy(dtype=float)
    std = np.stack([frame[f"std_{c}"].to_numpy(dtype=float) if f"std_{c}" in frame else np.full(len(frame), np.nan)
                    for c in names], axis=1)
    fig = plt.figure(figsize=(14, 13))
    gs = fig.add_gridspec(6, 2, height_ratios=[1, 1, 1, 1.1, 1.1, 0.5])
    for k, c in enumerate(names):
        a = fig.add_subplot(gs[k % 3, k // 3])
        scale, unit = (1.0, "m") if k < 3 else (180 / np.pi, "deg")
        a.fill_between(t[s], scale * (X[s, k] - 3 * std[s, k]), scale * (X[s, k] + 3 * std[s, k]), color="C1",
                       alpha=0.35, lw=0, label="+-3 std", zorder=1)
        a.plot(t[s], scale * X[s, k], color="C0", lw=1.0, label="estimate", zorder=2)
        if truth is not None:
            a.plot(t[s], scale * np.asarray(truth)[s, k], color="k", lw=0.9, ls="--", label="truth", zorder=3)
        a.set_ylabel(f"{c} [{unit}]")
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        if k == 0:
            a.legend(loc="upper right", fontsize=8)
    ae = fig.add_subplot(gs[3, :])
    if truth is not None:
        pos, ang = pose_errors(X, truth)
        ae.semilogy(t[s], 100 * pos[s], lw=0.7, label="position error [cm]")
        ae.semilogy(t[s], np.rad2deg(ang[s]), lw=0.7, label="orientation error [deg]")
        sp = 100 * 3 * np.linalg.norm(std[:, :3], axis=1)
        ae.semilogy(t[s], sp[s], lw=0.6, ls="--", color="C0", alpha=0.7, label="3 x position std [cm]")
        ae.set_ylabel("error [cm | deg] (log)")
        ae.set_title("errors against the truth", fontsize=9)
    else:
        ae.semilogy(t[s], 100 * 3 * np.linalg.norm(std[s, :3], axis=1), lw=0.7, label="3 x position std [cm]")
        ae.semilogy(t[s], np.rad2deg(3 * np.linalg.norm(std[s, 3:], axis=1)), lw=0.7, label="3 x orientation std [deg]")
        ae.set_ylabel("3 std [cm | deg] (log)")
        ae.set_title("uncertainty (no truth in the log)", fontsize=9)
    ae.set_xlabel("t [s]")
    ae.grid(alpha=0.3, which="both")
    ae.legend(loc="upper right", fontsize=8)
    _residual_panels(fig, gs[4, :], t, s, frame)
    _status_strip(fig.add_subplot(gs[5, :]), t, frame)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_evaluation(frame, evaluation, path, title="evaluation") -> Path:
    """The evaluation of ``frame`` (an :class:`cablepose.evaluation.Evaluation`): APE position (cm) and orientation (deg) over time on the evaluated rows with their
    rmse/mean/max in the titles; their empirical CDFs; per-axis errors (estimate - truth) over
    time; the status strip."""
    t = frame["t"].to_numpy(dtype=float)
    use = np.asarray(evaluation.rows_used, dtype=bool)
    rep = evaluation.report
    X = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    d = X - np.asarray(evaluation.truth, dtype=float)
    d[:, 3:] = (d[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    fig = plt.figure(figsize=(14, 12))
    gs = fig.add_gridspec(4, 3, height_ratios=[1, 1, 1, 0.5], width_ratios=[2, 2, 1.2])
    series = ((0, "position", 100 * np.asarray(evaluation.ape_trans_m), "cm", rep["ape"]["position_cm"]),
              (1, "orientation", np.rad2deg(np.asarray(evaluation.ape_rot_rad)), "deg",
               rep["ape"]["orientation_deg"]))
    tu = t[use]
    s = _decimate(int(use.sum()))
    for row, name, err, unit, st in series:
        a = fig.add_subplot(gs[row, :2])
        e = err[use]
        a.plot(tu[s], e[s], lw=0.6, color=f"C{row}")
        if st["count"]:
            a.axhline(st["rmse"], color="k", ls="--", lw=0.8, label=f"rmse {st['rmse']:.3f} {unit}")
            a.set_title(f"APE {name} over {st['count']} solved rows: rmse {st['rmse']:.3f}, mean {st['mean']:.3f}, "
                        f"median {st['median']:.3f}, max {st['max']:.3f} {unit}", fontsize=9)
            a.legend(loc="upper right", fontsize=8)
        else:
            a.set_title(f"APE {name}: no solved row with truth", fontsize=9)
        a.set_ylabel(f"APE {name} [{unit}]")
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        c = fig.add_subplot(gs[row, 2])
        if e.size:
            srt = np.sort(e)
            c.plot(srt, np.arange(1, srt.size + 1) / srt.size, color=f"C{row}")
            for q in (0.5, 0.95):
                c.axvline(np.quantile(srt, q), color="gray", ls=":", lw=0.8)
        c.set_xlabel(f"APE {name} [{unit}]")
        c.set_ylabel("fraction of rows")
        c.set_title(f"CDF of the {name} error (dotted: median, 95%)", fontsize=9)
        c.grid(alpha=0.3)
    sub = gs[2, :].subgridspec(1, 2, wspace=0.2)
    for j, (label, unit, scale, cols) in enumerate((("position", "cm", 100.0, range(3)),
                                                   ("orientation", "deg", 180 / np.pi, range(3, 6)))):
        a = fig.add_subplot(sub[0, j])
        for k in cols:
            name = ("x", "y", "z", "roll", "pitch", "yaw")[k]
            a.plot(tu[s], scale * d[use, k][s], lw=0.5, label=name, color=f"C{k % 3}")
        a.set_title(f"per-axis {label} error (estimate - truth) [{unit}]", fontsize=9)
        a.set_ylabel(f"error [{unit}]")
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        a.legend(loc="upper right", ncol=3, fontsize=7)
    _status_strip(fig.add_subplot(gs[3, :]), t, frame)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_estimate_errors(t, errors_by_label: dict, path, title="estimation errors") -> Path:
    """Position (cm) and orientation (deg) errors over time, one line per estimator."""
    t = np.asarray(t)
    s = _decimate(t.size)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
    for label, (pos_m, ang_rad) in errors_by_label.items():
        a1.plot(t[s], 100 * np.asarray(pos_m)[s], lw=0.7, label=label)
        a2.plot(t[s], np.rad2deg(np.asarray(ang_rad))[s], lw=0.7, label=label)
    a1.set_ylabel("position error [cm]")
    a2.set_ylabel("orientation error [deg]")
    a2.set_xlabel("t [s]")
    a1.set_title(title)
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(loc="upper right")
    fig.tight_layout()
    return _save(fig, path)
