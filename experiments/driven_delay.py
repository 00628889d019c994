"""Why the AHRS delay search fails on driven logs (issue 18), and what would be needed.

The self-calibration's global delay search (:func:`cablepose.calibration.selfcal.delay_search`)
compares the AHRS readings with the attitude of per-sample DK on the lengths and swivels. On
driven logs it gave 23-39 ms against a true 10 ms. This script runs that search on driven logs
(and on the 100 Hz swing for comparison) against several references, each on fold A, fold B
and the whole log:

- ``dk_sl``: the self-calibration's own reference (per-sample DK on lengths and swivels);
- ``truth``: the simulator's true attitude (what a perfect reference would give: the AHRS's
  own information about its delay);
- ``dk_sl`` on the same motion simulated with ``--errors none`` (the AHRS, lengths and swivels
  without noise, bias or stiction; the elastic cables stay): the part of the failure that is
  model error of the rigid-cable DK, not noise.

It prints, per log, the attitude rate (rms, and the share of its power below 0.5 Hz), the rms
error of the DK reference against the truth, the delay each search finds, and the delay's
expected scatter from the reference's noise alone, sigma_d = sigma_ref / (rate_rms sqrt(N))
(the curvature of the misfit in the delay is rate^2 per compared pair). It draws every
search's misfit against the lag into ``driven_delay_misfit.png``.

    python experiments/driven_delay.py --seeds 0,1,2 --duration 20 --log-dir out/driven_delay
    python experiments/driven_delay.py --seeds 0 --duration 60     # a longer driven log
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cablepose.calibration.selfcal import _mounting, delay_search, heldout_folds, stuck_swivels
from cablepose.calibration.solver import initial_poses
from cablepose.calibration.params import default_prior
from cablepose.models.robot import load_robot
from cablepose.models.rotations import rotation_from_rpy, wrap_angle

FIG_DIR = Path(__file__).resolve().parent / "figures"
CAL = "--ahrs-latency-ms 10 --ahrs-mounting-deg -0.6 0.1 0.1"
LOGS = {
    "driven": "--dynamics --rate 100 --duration {d:g} --errors {e}",
    "swing": "--trajectory swing --rate 100 --duration {d:g} --errors {e}",
}


def simulate(name: str, duration: float, errors: str, seed: int, out_dir: Path) -> Path:
    from cablepose.cli import main as cli_main

    path = out_dir / f"driven_delay_{name}_{errors}_{duration:g}s_{seed}.parquet"
    if not path.exists():
        opts = LOGS[name].format(d=duration, e=errors).split() + CAL.split()
        assert cli_main(["simulate", *opts, "--seed", str(seed), "--quiet", "--out", str(path)]) == 0
    return path


def dk_attitude(robot, log) -> np.ndarray:
    """Per-sample DK on lengths and swivels (the self-calibration's reference), (N, 3) rpy."""
    Z = log.measurements.copy()
    ch = robot.channel_slices()
    Z[:, ch["i"]] = np.nan
    S = Z[:, ch["s"]]
    S[stuck_swivels(robot, log.measurements)] = np.nan
    Z[:, ch["s"]] = S
    X = initial_poses(robot, log.t, Z, "sl", default_prior(robot).prior_value, 0.08, None)[0]
    return X[:, 3:]


def rate_stats(t, att) -> tuple[float, float]:
    """RMS attitude rate (deg/s) and the share of the rate's power below 0.5 Hz."""
    w = np.gradient(np.unwrap(att, axis=0), t, axis=0)
    rms = float(np.rad2deg(np.sqrt(np.mean(np.sum(w * w, axis=1)))))
    f = np.fft.rfftfreq(t.size, float(np.median(np.diff(t))))
    P = np.sum(np.abs(np.fft.rfft(w - w.mean(axis=0), axis=0)) ** 2, axis=1)
    return rms, float(P[f < 0.5].sum() / max(P.sum(), 1e-300))


def searches(robot, log, ref_att, label):
    """The delay search of the AHRS against ``ref_att`` on fold A, fold B and every row."""
    t = log.t
    A = log.measurements[:, robot.channel_slices()["i"]]
    fold = heldout_folds(t, max(1.0, float(t[-1] - t[0]) / 16.0))
    out = {}
    for part, rows in (("fold A", fold == 0), ("fold B", fold == 1), ("all", np.ones(t.size, bool))):
        d, lags, cost = delay_search(t, A, ref_att, rows)
        out[part] = {"delay_ms": 1e3 * d, "lags_ms": (1e3 * lags).tolist(), "cost": cost.tolist()}
    err = wrap_angle(ref_att - log.ground_truth[:, 3:])
    ok = np.isfinite(err).all(axis=1)
    e = err[ok]
    # robust per-axis scale, pooled (the search's Huber cost sees this, not the outliers' rms)
    sig = float(np.sqrt(np.mean((1.4826 * np.median(np.abs(e - np.median(e, axis=0)), axis=0)) ** 2)))
    out["ref_rms_err_deg"] = float(np.rad2deg(np.sqrt(np.mean(e ** 2))))
    out["ref_robust_err_deg"] = float(np.rad2deg(sig))
    out["ref_bias_deg"] = [float(v) for v in np.rad2deg(np.median(e, axis=0))]
    # the mounting each fold's staged stage would find (robust chordal mean of R_ref^T R_ahrs at the
    # true delay), against the truth -0.6 0.1 0.1 deg plus the AHRS's constant offset
    ia = np.isfinite(A).all(axis=1) & ok
    tq = t - 0.010
    ref = np.stack([np.interp(tq, t[ok], np.unwrap(ref_att[ok, k])) for k in range(3)], axis=1)
    off = np.asarray(log.metadata["calibration_truth"].get("attitude_offsets_rad", [0.0] * 3))
    true_m = np.deg2rad([-0.6, 0.1, 0.1]) + off
    for part, rows in (("fold A", fold == 0), ("fold B", fold == 1)):
        m = ia & rows & (tq >= t[0])
        est = _mounting(rotation_from_rpy(ref[m]), rotation_from_rpy(A[m]))
        out[part]["mounting_err_deg"] = [float(v) for v in np.rad2deg(est - true_m)]
    out["label"] = label
    return out


def main(argv=None) -> int:
    from cablepose.io.logs import read_log

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--logs", default="driven,swing")
    p.add_argument("--out-dir", default=str(FIG_DIR), help="the figure and the JSON (default experiments/figures)")
    p.add_argument("--log-dir", default=None, help="the simulated logs (default: --out-dir)")
    args = p.parse_args(argv)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir = Path(args.log_dir) if args.log_dir else out_dir
    log_dir.mkdir(parents=True, exist_ok=True)
    from calibration import memoize_motion  # experiments/calibration.py: one integration per motion

    memoize_motion()
    robot = load_robot()
    seeds = [int(s) for s in args.seeds.split(",")]
    result: dict = {}
    for name in [s.strip() for s in args.logs.split(",") if s.strip()]:
        for seed in seeds:
            log = read_log(simulate(name, args.duration, "realistic", seed, log_dir), robot)
            clean = read_log(simulate(name, args.duration, "none", seed, log_dir), robot)
            truth = log.ground_truth[:, 3:]
            # the true attitude at the lengths' time; the AHRS reads it 10 ms late
            rms, low = rate_stats(log.t, truth)
            n = int(np.isfinite(log.measurements[:, robot.channel_slices()["i"]]).all(axis=1).sum())
            runs = {"dk_sl": searches(robot, log, dk_attitude(robot, log), "DK on lengths and swivels"),
                    "truth": searches(robot, log, truth, "true attitude"),
                    "dk_sl_no_errors": searches(robot, clean, dk_attitude(robot, clean),
                                                "DK, --errors none (elastic cables only)")}
            for r in runs.values():
                # expected scatter of the delay from the reference's noise alone (per axis), one fold
                r["sigma_d_fold_ms"] = float(1e3 * np.deg2rad(r["ref_robust_err_deg"])
                                             / (np.deg2rad(rms) / np.sqrt(3.0) * np.sqrt(n / 2.0)))
            key = f"{name}_{args.duration:g}s_seed{seed}"
            result[key] = {"rate_rms_deg_s": rms, "rate_power_below_0.5Hz": low, "ahrs_readings": n, **runs}
            print(f"\n{key}: attitude rate {rms:.1f} deg/s rms ({100 * low:.0f}% of its power below 0.5 Hz), "
                  f"{n} AHRS readings; true delay 10 ms")
            for k, r in runs.items():
                print(f"  {k:16s} reference error {r['ref_robust_err_deg']:.2f} deg (robust; rms "
                      f"{r['ref_rms_err_deg']:.2f}, median {np.round(r['ref_bias_deg'], 2)}); delay fold A "
                      f"{r['fold A']['delay_ms']:.1f}, fold B {r['fold B']['delay_ms']:.1f}, all "
                      f"{r['all']['delay_ms']:.1f} ms; expected scatter per fold from the reference's noise "
                      f"{r['sigma_d_fold_ms']:.1f} ms; mounting error fold A "
                      f"{np.round(r['fold A']['mounting_err_deg'], 2)}, B {np.round(r['fold B']['mounting_err_deg'], 2)}"
                      " deg", flush=True)
    (out_dir / "driven_delay.json").write_text(json.dumps(result, indent=1))
    plot(result, out_dir / "driven_delay_misfit.png")
    print(f"\nwrote {out_dir / 'driven_delay.json'} and {out_dir / 'driven_delay_misfit.png'}")
    return 0


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(result)
    refs = ("dk_sl", "dk_sl_no_errors", "truth")
    fig, axes = plt.subplots(len(keys), len(refs), figsize=(4.2 * len(refs), 2.6 * len(keys)), squeeze=False)
    for i, key in enumerate(keys):
        for j, ref in enumerate(refs):
            ax = axes[i, j]
            r = result[key][ref]
            for part, style in (("fold A", "-"), ("fold B", "--"), ("all", "-")):
                c = np.asarray(r[part]["cost"], float)
                lags = np.asarray(r[part]["lags_ms"], float)
                c = (c - np.nanmin(c)) / max(np.nanmax(c) - np.nanmin(c), 1e-300)
                ax.plot(lags, c, style, lw=1.6 if part == "all" else 1.0,
                        label=f"{part}: {r[part]['delay_ms']:.1f} ms")
            ax.axvline(10.0, color="k", lw=0.8, ls=":")
            ax.set_title(f"{key}\n{r['label']} ({r['ref_rms_err_deg']:.2f} deg rms)", fontsize=8)
            ax.legend(fontsize=6)
            ax.set_xlabel("lag (ms)", fontsize=7)
            ax.set_ylabel("misfit (normalized)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
