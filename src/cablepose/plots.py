"""PNG plots of simulated runs and estimates (matplotlib, no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_simulation", "plot_estimate_errors"]


def _decimate(n: int, max_points: int = 20000) -> slice:
    return slice(None, None, max(1, n // max_points))


def plot_simulation(t, truth, tensions_n, path, tension_bounds_n=None, title="simulated run") -> Path:
    """3D path, orientation (deg) and tensions (N) over time."""
    t = np.asarray(t)
    s = _decimate(t.size)
    fig = plt.figure(figsize=(13, 8))
    ax = fig.add_subplot(2, 2, (1, 3), projection="3d")
    ax.plot(truth[s, 0], truth[s, 1], truth[s, 2], lw=0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax2 = fig.add_subplot(2, 2, 2)
    for k, name in enumerate(("roll", "pitch", "yaw")):
        ax2.plot(t[s], np.rad2deg(truth[s, 3 + k]), lw=0.8, label=name)
    ax2.set_ylabel("angle [deg]")
    ax2.legend(loc="upper right")
    ax2.grid(alpha=0.3)
    ax3 = fig.add_subplot(2, 2, 4, sharex=ax2)
    for i in range(tensions_n.shape[1]):
        ax3.plot(t[s], tensions_n[s, i], lw=0.8, label=f"tau{i + 1}")
    if tension_bounds_n is not None:
        for b in tension_bounds_n:
            ax3.axhline(b, color="k", ls="--", lw=0.8)
    ax3.set_xlabel("t [s]")
    ax3.set_ylabel("tension [N]")
    ax3.legend(loc="upper right", ncol=2)
    ax3.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
