"""Monte Carlo benchmark of the self-calibration (issue 9).

For each regime (``cablepose.sim.dynamics.simulate_regime``: a free ``swing``, ``driven``
point-to-point motion with residual swings, the ``quasi_static`` eq. 18 raster) the true motion
is simulated once; every run then draws a new calibration truth of the issue's size (length
offsets U(+-2 cm), swivel offsets U(+-2 deg), AHRS mounting rotation U(+-1 deg) per axis, AHRS
latency 10 ms, swivel latency 5 ms) and new Gaussian noise (the robot file's Table 3 std),
makes the readings with :func:`cablepose.calibration.miscalibrated_measurements` (the exact
delayed forward model) and calibrates them. Per parameter it reports the fraction of runs in
which the parameter was found observable, the coverage (|estimate - truth| <= 3 reported std
among those runs), the mean reported std against the Cramer-Rao bound (free poses, same prior),
and, for the first ``--estimator-runs`` runs, the smoother's and batch DK's mean errors with the
nominal (none), the estimated and the true calibration, and (attribution) the smoother's with
the true calibration except one group at its estimated value. The **oracle at the bound**
(``--oracle-draws``) scores the same estimators with calibrations drawn from N(truth, the
Cramer-Rao covariance of the same log and prior): the error ratio (against the true
calibration) that an estimator exactly at the bound would reach, i.e. how far the issue's
<= 1.10 target is within the information of the data with free poses. ``--motion-prior-crb``
compares, on each regime's first run, the bound with free poses with the bound when the poses
and twists follow the smoother's WNOA prior (q as the smoother chose it on that log;
:mod:`cablepose.calibration.motion_crb`): whether a joint calibration with the motion prior
could carry more information. Finally the calibration of the paper's 73,891-sample log is
timed beside the smoother (with marginals, the CLI default) in the same run.

Usage (50 runs of 60 s logs: about 15 minutes on 2 shared cores without the timing)::

    .venv/bin/python experiments/calibration.py --runs 50 --duration 60 --qs-samples 8000 --li-runs 5 \
        --estimator-runs 3 --oracle-draws 3 --motion-prior-crb --no-timing
    .venv/bin/python experiments/calibration.py --runs 5 --regimes swing --no-timing   # quick look
    # the delays' honesty on the swing (second stage, as in the lab's two-step procedure)
    .venv/bin/python experiments/calibration.py --runs 20 --duration 30 --regimes quasi_static,swing \
        --li-runs 0 --estimator-runs 0 --no-timing [--swing-amplitude-deg 60 45]

Writes ``experiments/figures/calibration.png`` and ``experiments/figures/calibration.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cablepose.calibration import apply_calibration, calibrate, calibration_crb, miscalibrated_measurements
from cablepose.calibration.params import GROUPS, group_slices, parameter_groups, parameter_names
from cablepose.models.robot import load_robot
from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

FIG_DIR = Path(__file__).resolve().parent / "figures"
PAPER_N = 73891


def truth_draw(rng: np.random.Generator, n: int, imu_delay_s: float, swivel_delay_s: float) -> np.ndarray:
    sl = group_slices(n)
    c = np.zeros(3 * n + 5)
    c[sl["lengths"]] = rng.uniform(-0.02, 0.02, n)
    c[sl["swivels"]] = np.deg2rad(rng.uniform(-2.0, 2.0, n))
    c[sl["imu"]] = np.deg2rad(rng.uniform(-1.0, 1.0, 3))
    c[sl["imu_delay"]] = imu_delay_s
    c[sl["swivel_delay"]] = swivel_delay_s
    return c


def motion(robot, regime: str, duration_s: float, rate_hz: float, qs_samples: int, swing_amplitude_deg=None):
    t0 = time.perf_counter()
    if regime == "quasi_static":
        # the whole eq. 18 raster (the workspace diversity that separates the offsets from the
        # poses), decimated to qs_samples samples over its 3650 s
        from cablepose.sim.statics import solve_statics
        from cablepose.sim.trajectories import paper_trajectory

        tr = paper_trajectory(samples=qs_samples)
        t, X = tr.t, solve_statics(robot, tr.controlled).xyz_rpy
        rate_hz = qs_samples / tr.t[-1]
        duration_s = tr.t[-1]
    else:
        from cablepose.sim.dynamics import simulate_regime

        options = {"amplitude_deg": tuple(swing_amplitude_deg)} if regime == "swing" and swing_amplitude_deg else {}
        sim = simulate_regime(robot, regime, duration_s, rate_hz, **options)
        t, X = sim.t, sim.truth
    ok = np.isfinite(X).all(axis=1)
    print(f"{regime}: simulated {X.shape[0]} samples ({duration_s:g} s at {rate_hz:g} Hz) in "
          f"{time.perf_counter() - t0:.1f} s; attitude rate rms "
          f"{np.rad2deg(np.sqrt(np.nanmean(np.diff(X[ok, 3:], axis=0) ** 2, axis=0)) * rate_hz).round(1)} deg/s")
    return t, X


def pose_errors(X_est, ok, X_true):
    ok = ok & np.isfinite(X_est).all(axis=1)
    if not ok.any():
        return np.nan, np.nan
    pos = np.linalg.norm(X_est[ok, :3] - X_true[ok, :3], axis=1).mean()
    ori = np.rad2deg(rotation_angle_between(rotation_from_rpy(X_est[ok, 3:]), rotation_from_rpy(X_true[ok, 3:]))).mean()
    return float(pos), float(ori)


ATTRIBUTION_GROUPS = ("lengths", "swivels", "imu", "imu_delay", "swivel_delay")


def oracle_draws(robot, c_true, crb_cov, rng, k):
    """k calibrations drawn from N(truth, the Cramer-Rao covariance of the same log) (solver
    tangent: the AHRS mounting perturbed as R_imu Exp(delta)): what an estimator exactly at
    the bound would return."""
    from cablepose.calibration.model import retract_calibration

    w, V = np.linalg.eigh(0.5 * (crb_cov + crb_cov.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))
    return [retract_calibration(c_true, robot.n_cables, L @ rng.normal(size=c_true.size)) for _ in range(k)]


def estimator_errors(robot, t, X, Z, cal, c_true, sensors, attribution=True, oracle=(), oracle_motion=()):
    """Smoother and batch DK mean errors (cm, deg) with nominal, estimated and true calibration.

    ``oracle``: calibration vectors drawn from N(truth, Cramer-Rao covariance)
    (:func:`oracle_draws`); each is scored like the others (``oracle_<i>``): the error ratio an
    estimator at the bound would reach. ``oracle_motion``: the same with the Cramer-Rao covariance
    of poses under the smoother's WNOA prior (``motion_<i>``): what a calibration jointly with
    the motion prior could reach at best.

    With ``attribution`` also the smoother's errors with the true calibration except one group
    at its estimated (returned) value (``true_but_<group>``): which group's calibration error
    makes the estimated calibration worse than the true one."""
    from dataclasses import replace

    from cablepose.smoothing.smoother import smooth_trajectory
    from cablepose.solvers.batch import solve_batch
    from cablepose.solvers.termination import set_b

    true_cal = replace(cal, value=c_true)
    out = {}
    cases = [("nominal", Z), ("estimated", apply_calibration(robot, t, Z, cal)),
             ("true", apply_calibration(robot, t, Z, true_cal))]
    cases += [(f"oracle_{i}", apply_calibration(robot, t, Z, replace(cal, value=v))) for i, v in enumerate(oracle)]
    cases += [(f"motion_{i}", apply_calibration(robot, t, Z, replace(cal, value=v)))
              for i, v in enumerate(oracle_motion)]
    for label, Zc in cases:
        res = smooth_trajectory(robot, t, Zc, sensors=sensors, marginals=False)
        ps, os_ = pose_errors(res.xyz_rpy, res.ok, X)
        traj = solve_batch(robot, Zc, set_b(robot, 3.0), sensors=sensors, covariance=False)
        pb, ob = pose_errors(traj.xyz_rpy, traj.ok, X)
        out[label] = {"smooth_pos_cm": 100 * ps, "smooth_ori_deg": os_, "batch_pos_cm": 100 * pb, "batch_ori_deg": ob}
    if attribution:
        sl = group_slices(robot.n_cables)
        for g in ATTRIBUTION_GROUPS:
            v = c_true.copy()
            v[sl[g]] = cal.value[sl[g]]
            if np.array_equal(v, c_true):
                ps, os_ = out["true"]["smooth_pos_cm"] / 100, out["true"]["smooth_ori_deg"]
            else:
                res = smooth_trajectory(robot, t, apply_calibration(robot, t, Z, replace(cal, value=v)),
                                        sensors=sensors, marginals=False)
                ps, os_ = pose_errors(res.xyz_rpy, res.ok, X)
            out[f"true_but_{g}"] = {"smooth_pos_cm": 100 * ps, "smooth_ori_deg": os_}
    return out


def motion_prior_bound(robot, t, X, Z, c_true, prior, sensors):
    """The Cramer-Rao bound with free poses against the bound with poses and twists following
    the smoother's WNOA prior (q per interval, as the smoother chose it on this log with the true
    calibration applied), same log, calibration and prior. Returns (a dict per parameter, the
    motion-prior bound's covariance)."""
    from dataclasses import replace

    from cablepose.calibration import default_prior
    from cablepose.calibration.motion_crb import calibration_crb_motion_prior
    from cablepose.smoothing.smoother import smooth_trajectory

    pr = default_prior(robot) if prior is None else prior
    cal = replace(pr, value=c_true)
    res = smooth_trajectory(robot, t, apply_calibration(robot, t, Z, cal), sensors=sensors, marginals=False)
    q = res.psd.q_intervals(t) if res.psd is not None else res.prior.q
    free = calibration_crb(robot, t, X, c_true, sensors=sensors, prior=prior)
    t0 = time.perf_counter()
    mp, mp_cov = calibration_crb_motion_prior(robot, t, X, c_true, q, sensors=sensors, prior=pr,
                                              return_covariance=True)
    seconds = time.perf_counter() - t0
    names = parameter_names(robot.n_cables)
    prior_std = pr.prior_std
    from cablepose.calibration.motion_crb import time_shift_prior_check

    q_med = np.median(np.atleast_2d(q), axis=0)
    out = {"q_median": q_med.tolist(), "seconds": seconds, "parameters": {},
           "time_shift_check": time_shift_prior_check(t, X, q_med) if np.isfinite(X).all() else None}
    for j in np.flatnonzero(np.isfinite(free)):
        out["parameters"][names[j]] = {"free": float(free[j]), "motion_prior": float(mp[j]),
                                       "ratio": float(mp[j] / free[j]), "prior_std": float(prior_std[j])}
    return out, mp_cov


def print_motion_crb(m):
    q = np.array(m["q_median"])
    print(f"  Cramer-Rao bound with the smoother's WNOA prior (median q: rot {q[:3].mean():.3g} rad^2/s^3, "
          f"trans {q[3:].mean():.3g} m^2/s^3) over the bound with free poses (first run's log):")
    for nm, v in m["parameters"].items():
        unit = 1e3 if nm.endswith("_s") else (np.rad2deg(1.0) if nm.endswith("_rad") else 100.0)
        flag = "  (prior-limited)" if v["free"] > 0.5 * v["prior_std"] else ""
        print(f"    {nm:20s} free {v['free'] * unit:9.4f}  motion prior {v['motion_prior'] * unit:9.4f}  "
              f"ratio {v['ratio']:.3f}{flag}")
    c = m.get("time_shift_check")
    if c:
        print(f"    time offsets: the WNOA cost of the true motion shifted by exactly {1e3 * c['d_s']:.0f} ms changes by "
              f"{c['exact_shift_change']:+.1f} (of {c['cost_truth']:.0f}); along the linearized shift x +- d dx/dt "
              f"the bound sees {c['linearized_curvature']:.1f}: a stationary prior does not know when a motion "
              f"happened, the bound's gain on the delays is its linearization")


def stage_one_prior(robot, c_true, stage1, rng):
    """The prior of a second-stage (dynamic) calibration, as the first stage's calibration
    file would give it: the static parameters it estimated (in most of its runs) at the truth
    plus noise of its median reported std, with that std; everything else (what it found
    unobservable, and the time offsets) at the default weak prior."""
    from cablepose.calibration import Calibration, default_prior

    stage1_std, stage1_observable = stage1
    pr = default_prior(robot)
    v, sd = pr.prior_value.copy(), pr.prior_std.copy()
    static = np.isin(parameter_groups(robot.n_cables), ("lengths", "swivels", "imu")) & stage1_observable
    sd[static] = stage1_std[static]
    v[static] = c_true[static] + rng.normal(size=int(static.sum())) * sd[static]
    return Calibration(robot.n_cables, v, sd, np.zeros(v.size, bool), v.copy(), sd.copy(),
                       {"source": "simulated first-stage calibration"})


def run_regime(robot, regime, args, rng, stage1_std=None):
    n = robot.n_cables
    t, X = motion(robot, regime, args.duration, args.rate, args.qs_samples, args.swing_amplitude_deg)
    names = parameter_names(n)
    rows = {"truth": [], "value": [], "std": [], "estimated": [], "crb": [], "seconds": [], "marginal": []}
    est_errors = []
    motion_crb = None
    for r in tqdm(range(args.runs), desc=f"{regime} ({args.sensors})", disable=args.quiet):
        c = truth_draw(rng, n, args.imu_delay, args.swivel_delay)
        Z = miscalibrated_measurements(robot, t, X, c)
        Z = Z + rng.normal(size=Z.shape) * robot.channel_std
        t0 = time.perf_counter()
        prior = None if stage1_std is None else stage_one_prior(robot, c, stage1_std, rng)
        limits = None
        if prior is not None and args.stage2_ratio is not None:
            from cablepose.calibration.params import OBSERVABILITY_LIMIT

            limits = {**OBSERVABILITY_LIMIT, "ratio": args.stage2_ratio}
        res = calibrate(robot, t, Z, sensors=args.sensors, prior=prior, limits=limits)
        rows["seconds"].append(time.perf_counter() - t0)
        cal = res.calibration
        rows["truth"].append(c)
        rows["value"].append(cal.value)
        rows["std"].append(cal.std)
        rows["estimated"].append(cal.estimated)
        ms = cal.info.get("marginal_std", {})
        rows["marginal"].append([ms.get(nm, np.nan) for nm in names])
        crb, crb_cov = calibration_crb(robot, t, X, c, sensors=args.sensors, prior=prior, return_covariance=True)
        rows["crb"].append(crb)
        mp_cov = None
        if args.motion_prior_crb and (r == 0 or r < args.estimator_runs):
            mp, mp_cov = motion_prior_bound(robot, t, X, Z, c, prior, args.sensors)
            if r == 0:
                motion_crb = mp
        if r < args.estimator_runs:
            oracle = oracle_draws(robot, c, crb_cov, rng, args.oracle_draws)
            oracle_mp = () if mp_cov is None else oracle_draws(robot, c, mp_cov, rng, args.oracle_draws)
            est_errors.append(estimator_errors(robot, t, X, Z, cal, c, args.sensors, not args.no_attribution, oracle,
                                               oracle_mp))
    A = {k: np.array(v) for k, v in rows.items()}
    groups = parameter_groups(n)
    asked = np.isin(groups, [g for g in GROUPS if g != "scale"])
    per = []
    for j in np.flatnonzero(asked):
        e = A["estimated"][:, j]
        err = A["value"][:, j] - A["truth"][:, j]
        within = np.abs(err[e]) <= 3 * A["std"][e, j]
        unit = 1e3 if names[j].endswith("_s") else (np.rad2deg(1.0) if names[j].endswith("_rad") else 100.0)
        uname = "ms" if names[j].endswith("_s") else ("deg" if names[j].endswith("_rad") else "cm")
        per.append({
            "parameter": names[j], "unit": uname,
            "observable_fraction": float(e.mean()),
            "coverage_3std": float(within.mean()) if e.any() else None,
            "mean_std": float(A["std"][e, j].mean() * unit) if e.any() else None,
            "mean_crb": float(A["crb"][:, j].mean() * unit),
            "std_over_crb": float((A["std"][e, j] / A["crb"][e, j]).mean()) if e.any() else None,
            "rms_error": float(np.sqrt(np.mean(err[e] ** 2)) * unit) if e.any() else None,
            "rms_z": float(np.sqrt(np.mean((err[e] / A["std"][e, j]) ** 2))) if e.any() else None,
            # mean of z = (estimate - truth) / reported std: the bias in units of the reported std
            "mean_z": float(np.mean(err[e] / A["std"][e, j])) if e.any() else None,
            # every run's marginal std at the joint solution (estimated or not) over the bound
            "marginal_std_over_crb_all_runs": float(np.mean(A["marginal"][:, j] / A["crb"][:, j])),
            "mean_marginal_std_all_runs": float(np.mean(A["marginal"][:, j]) * unit),
            "truth_example": float(A["truth"][0, j] * unit),
        })
    summary = {"regime": regime, "sensors": args.sensors, "runs": args.runs, "samples": int(t.size),
               "stage": "first (default weak prior)" if stage1_std is None else
               "second (static parameters' prior from the quasi-static stage" +
               (f", observability ratio {args.stage2_ratio:g})" if args.stage2_ratio is not None else ")"),
               # per parameter over the runs that estimated it: what a first-stage file reports
               "median_std_estimated_full": [float(np.median(A["std"][A["estimated"][:, j], j]))
                                             if A["estimated"][:, j].any() else float("nan") for j in range(len(names))],
               "observable_full": (np.mean(A["estimated"], axis=0) >= 0.5).tolist(),
               "seconds_per_calibration": float(np.median(A["seconds"])), "parameters": per,
               "estimators": est_errors, "motion_prior_crb": motion_crb, "z": ((A["value"] - A["truth"]) / A["std"])[:, asked].tolist(),
               "estimated": A["estimated"][:, asked].tolist()}
    return summary


def print_regime(s):
    print(f"\n== {s['regime']} ({s['sensors']}, {s['samples']} samples, {s['runs']} runs, {s['stage']} stage; "
          f"median {s['seconds_per_calibration']:.2f} s per calibration)")
    print(f"{'parameter':20s} {'observable':>10s} {'cover3sd':>9s} {'std':>9s} {'CRB':>9s} {'std/CRB':>8s} "
          f"{'rms err':>9s} {'rms z':>6s} {'mean z':>6s} {'marg/CRB':>8s} unit")
    for p in s["parameters"]:
        def f(v, fmt):
            return format(v, fmt) if v is not None else "-"
        print(f"{p['parameter']:20s} {p['observable_fraction']:10.2f} {f(p['coverage_3std'], '9.2f')} "
              f"{f(p['mean_std'], '9.4f')} {p['mean_crb']:9.4f} {f(p['std_over_crb'], '8.2f')} "
              f"{f(p['rms_error'], '9.4f')} {f(p['rms_z'], '6.2f')} {f(p['mean_z'], '6.2f')} "
              f"{p['marginal_std_over_crb_all_runs']:8.2f} "
              f"{p['unit']}")
    if s["estimators"]:
        print("estimator mean errors (cm / deg) over the first runs, by calibration applied:")
        for label in ("nominal", "estimated", "true"):
            v = {k: np.nanmean([e[label][k] for e in s["estimators"]]) for k in s["estimators"][0][label]}
            print(f"  {label:10s} smoother {v['smooth_pos_cm']:.3f} cm {v['smooth_ori_deg']:.3f} deg; "
                  f"batch DK {v['batch_pos_cm']:.3f} cm {v['batch_ori_deg']:.3f} deg")
        oracle = sorted(k for k in s["estimators"][0] if k.startswith("oracle_"))
        motion = sorted(k for k in s["estimators"][0] if k.startswith("motion_"))
        for label, keys, what in (("oracle", oracle, "free poses"), ("oracle WNOA", motion, "the WNOA motion prior")):
            if not keys:
                continue
            v = {k: np.nanmean([e[o][k] for e in s["estimators"] for o in keys]) for k in s["estimators"][0]["true"]}
            print(f"  {label:10s} smoother {v['smooth_pos_cm']:.3f} cm {v['smooth_ori_deg']:.3f} deg; "
                  f"batch DK {v['batch_pos_cm']:.3f} cm {v['batch_ori_deg']:.3f} deg   "
                  f"(calibration drawn from N(truth, Cramer-Rao covariance with {what}), {len(keys)} per run)")
        for est_name in ("smooth", "batch"):
            for k in ("pos_cm", "ori_deg"):
                key = f"{est_name}_{k}"
                est = [e["estimated"][key] / e["true"][key] for e in s["estimators"]]
                line = (f"  {'smoother' if est_name == 'smooth' else 'batch DK'} {k[:3]} error / true calibration's: "
                        f"estimated mean {np.mean(est):.3f} max {np.max(est):.3f}")
                if oracle:
                    orc = [e[o][key] / e["true"][key] for e in s["estimators"] for o in oracle]
                    line += f"; oracle at the bound mean {np.mean(orc):.3f} max {np.max(orc):.3f}"
                if motion:
                    orc = [e[o][key] / e["true"][key] for e in s["estimators"] for o in motion]
                    line += f"; at the WNOA bound mean {np.mean(orc):.3f} max {np.max(orc):.3f}"
                print(line + " (target <= 1.10)")
        if "true_but_imu" in s["estimators"][0]:
            print("  attribution: smoother error with the true calibration except one group at its estimate, "
                  "over the true calibration's (position, orientation):")
            for g in ATTRIBUTION_GROUPS:
                rp = np.mean([e[f"true_but_{g}"]["smooth_pos_cm"] / e["true"]["smooth_pos_cm"] for e in s["estimators"]])
                ro = np.mean([e[f"true_but_{g}"]["smooth_ori_deg"] / e["true"]["smooth_ori_deg"]
                              for e in s["estimators"]])
                print(f"    {g:13s} {rp:.3f} {ro:.3f}")
    if s.get("motion_prior_crb"):
        print_motion_crb(s["motion_prior_crb"])


def timing(robot, rng, sensors, repeats=2):
    """Calibration of the paper's 73,891-sample log beside the smoother, same run: ``repeats``
    alternating triples (calibrate, smoother with marginals, smoother without) on the same log;
    the ratio is the median of the triples' ratios (a shared machine's load changes between
    them)."""
    from cablepose.sim.statics import solve_statics
    from cablepose.sim.trajectories import paper_trajectory
    from cablepose.smoothing.smoother import smooth_trajectory

    tr = paper_trajectory(samples=PAPER_N)
    X = solve_statics(robot, tr.controlled).xyz_rpy
    c = truth_draw(rng, robot.n_cables, 0.010, 0.005)
    Z = miscalibrated_measurements(robot, tr.t, X, c) + rng.normal(size=(tr.t.size, robot.n_channels)) * robot.channel_std
    triples = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        res = calibrate(robot, tr.t, Z, sensors=sensors)
        t_cal = time.perf_counter() - t0
        Zc = apply_calibration(robot, tr.t, Z, res.calibration)
        t0 = time.perf_counter()
        smooth_trajectory(robot, tr.t, Zc, sensors=sensors, marginals=True)
        t_smooth = time.perf_counter() - t0
        t0 = time.perf_counter()
        smooth_trajectory(robot, tr.t, Zc, sensors=sensors, marginals=False)
        triples.append((t_cal, t_smooth, time.perf_counter() - t0))
    T = np.array(triples)
    r_m, r_nm = np.median(T[:, 0] / T[:, 1]), np.median(T[:, 0] / T[:, 2])
    out = {"samples": PAPER_N, "triples_s": T.tolist(), "calibrate_s": float(np.median(T[:, 0])),
           "smoother_marginals_s": float(np.median(T[:, 1])), "smoother_s": float(np.median(T[:, 2])),
           "ratio_vs_smoother_marginals": float(r_m), "ratio_vs_smoother": float(r_nm),
           "iterations": res.iterations, "unobservable": list(res.calibration.unobservable)}
    print(f"\n== timing, {PAPER_N} samples (quasi-static eq. 18 path, {sensors}; {len(T)} alternating triples): "
          f"calibrate {', '.join(f'{v:.1f}' for v in T[:, 0])} s ({res.iterations} iterations; unobservable: "
          f"{', '.join(res.calibration.unobservable) or 'none'}); smoother {', '.join(f'{v:.1f}' for v in T[:, 1])} s "
          f"with marginals, {', '.join(f'{v:.1f}' for v in T[:, 2])} s without; median ratio {r_m:.2f} / {r_nm:.2f} "
          f"(target <= 2)")
    return out


def plot(summaries, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(summaries)
    fig, axes = plt.subplots(3, k, figsize=(5.5 * k, 11.0), squeeze=False)
    for i, s in enumerate(summaries):
        names = [p["parameter"].replace("_offset", "").replace("imu_rotvec_", "imu_") for p in s["parameters"]]
        x = np.arange(len(names))
        ax = axes[0, i]
        obs = [p["observable_fraction"] for p in s["parameters"]]
        cov = [p["coverage_3std"] if p["coverage_3std"] is not None else 0.0 for p in s["parameters"]]
        ax.bar(x - 0.2, obs, 0.4, label="observable (fraction of runs)")
        ax.bar(x + 0.2, cov, 0.4, label="within 3 std (of observable runs)")
        ax.axhline(0.95, color="k", ls="--", lw=0.8, label="95% target")
        ax.set_xticks(x, names, rotation=70, fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("fraction of runs")
        ax.set_title(f"{s['regime']} ({s['sensors']}, {s['runs']} runs)")
        ax.legend(fontsize=7, loc="lower left")
        ax = axes[1, i]
        ratio = [p["std_over_crb"] if p["std_over_crb"] is not None else np.nan for p in s["parameters"]]
        ax.bar(x, ratio, 0.6, color="tab:green")
        ax.axhline(1.5, color="r", ls="--", lw=0.8, label="1.5x target")
        ax.axhline(1.0, color="k", lw=0.6)
        ax.set_xticks(x, names, rotation=70, fontsize=7)
        ax.set_ylabel("reported std / Cramer-Rao bound")
        ax.legend(fontsize=7)
    for i, s in enumerate(summaries):
        ax = axes[2, i]
        ests = s.get("estimators") or []
        if not ests:
            ax.axis("off")
            continue
        cases = [("estimated", ["estimated"])]
        for label, prefix in (("oracle, free-pose bound", "oracle_"),
                              ("oracle, WNOA bound (linearized: its delay gain is not real)", "motion_")):
            keys = sorted(k for k in ests[0] if k.startswith(prefix))
            if keys:
                cases.append((label, keys))
        metrics = [("smooth_pos_cm", "smoother pos"), ("smooth_ori_deg", "smoother ori"),
                   ("batch_pos_cm", "batch pos"), ("batch_ori_deg", "batch ori")]
        x = np.arange(len(metrics))
        width = 0.8 / len(cases)
        for j, (label, keys) in enumerate(cases):
            vals = [np.mean([e[kk][m] / e["true"][m] for e in ests for kk in keys]) for m, _ in metrics]
            ax.bar(x - 0.4 + width * (j + 0.5), vals, width, label=label)
        ax.axhline(1.1, color="r", ls="--", lw=0.8, label="1.10 target")
        ax.axhline(1.0, color="k", lw=0.6)
        ax.set_xticks(x, [m[1] for m in metrics], fontsize=8)
        ax.set_ylabel("error / error with the true calibration")
        ax.set_title(f"{s['regime']}: {len(ests)} scored runs", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------ issue 18: the default self-calibration

#: name -> simulate options (the shipped CLI's); "cal" cases have the issue's 10 ms AHRS latency
#: and -0.6 0.1 0.1 deg mounting, "clean" cases nothing to calibrate
ISSUE18_CASES = {
    "swing100_cal": "--trajectory swing --rate 100 --duration 49 --ahrs-latency-ms 10 "
                    "--ahrs-mounting-deg -0.6 0.1 0.1 --errors realistic --seed 3",
    "swing100_clean": "--trajectory swing --rate 100 --duration 49 --errors realistic --seed 7",
    "swing1k_ahrs100_cal": "--trajectory swing --rate 1000 --duration 30 --ahrs-rate 100 --ahrs-latency-ms 10 "
                           "--ahrs-mounting-deg -0.6 0.1 0.1 --errors realistic --seed 3",
    "swing1k_ahrs100_cal49": "--trajectory swing --rate 1000 --duration 49 --ahrs-rate 100 --ahrs-latency-ms 10 "
                             "--ahrs-mounting-deg -0.6 0.1 0.1 --errors realistic --seed 3",
    "swing1k_ahrs100_clean": "--trajectory swing --rate 1000 --duration 20 --ahrs-rate 100 --errors realistic "
                             "--seed 5",
    "swing1k_ahrs10_cal": "--trajectory swing --rate 1000 --duration 30 --ahrs-rate 10 --ahrs-latency-ms 10 "
                          "--ahrs-mounting-deg -0.6 0.1 0.1 --errors realistic --seed 4",
    "driven100_cal": "--dynamics --rate 100 --duration 40 --ahrs-latency-ms 10 --ahrs-mounting-deg -0.6 0.1 0.1 "
                     "--errors realistic --seed 3",
    "driven100_clean": "--dynamics --rate 100 --duration 40 --errors realistic --seed 7",
    "quasi_static_cal": "--samples 3000 --ahrs-latency-ms 10 --ahrs-mounting-deg -0.6 0.1 0.1 --errors realistic "
                        "--seed 3",
    "quasi_static_clean": "--samples 3000 --errors realistic --seed 7",
}


def true_calibration_of(robot, meta: dict):
    """The simulator's ``calibration_truth`` as a :class:`Calibration` (the AHRS's own bias and
    drift, not calibration parameters, are left out)."""
    from cablepose.calibration import Calibration

    n = robot.n_cables
    sl = group_slices(n)
    ct = meta["calibration_truth"]
    c = np.zeros(3 * n + 5)
    c[sl["lengths"]] = ct["length_offsets_m"]
    c[sl["swivels"]] = ct["swivel_offsets_rad"]
    c[sl["imu"]] = ct["ahrs_mounting_rotvec_rad"]
    c[sl["imu_delay"]] = ct["time_offsets_s"]["attitude_minus_lengths"]
    c[sl["swivel_delay"]] = ct["time_offsets_s"]["swivels_minus_lengths"]
    c[sl["scale"]] = ct["length_scale_errors"]
    one = np.ones_like(c)
    return Calibration(n, c, one * 1e-6, np.ones(c.size, bool), c.copy(), one * 1e-6, {"source": "truth"})


def smoother_scores(robot, log, mode: str, cal=None):
    """Mean position (cm) / orientation (deg) error, the share of rows within 3 std per axis and
    the solve's seconds of ``cablepose.estimate`` in ``mode`` (default options, no
    self-calibration) on ``log`` with calibration ``cal`` applied as the pipeline applies it
    (the streams re-timed and corrected; the AHRS latency std the smoothers count is the
    calibration's std where it estimated the delay, else the robot file's)."""
    from dataclasses import replace as dc_replace

    from cablepose.api import estimate
    from cablepose.pipeline import latency_after_calibration

    if cal is not None:
        log = dc_replace(log, measurements=apply_calibration(robot, log.t, log.measurements, cal))
        robot = latency_after_calibration(robot, cal)
    t0, c0 = time.perf_counter(), time.process_time()
    fr = estimate(log, robot, mode=mode, no_self_calibrate=True)
    el, cpu = time.perf_counter() - t0, time.process_time() - c0
    X = fr[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    T = log.ground_truth
    ok = np.isfinite(X).all(axis=1) & np.isfinite(T).all(axis=1)
    E = np.abs(X - T)
    E[:, 3:] = np.abs((X[:, 3:] - T[:, 3:] + np.pi) % (2 * np.pi) - np.pi)
    S = fr[["std_x", "std_y", "std_z", "std_roll", "std_pitch", "std_yaw"]].to_numpy(dtype=float)
    within = np.mean(E[ok] <= 3.0 * S[ok], axis=0)
    return {"pos_cm": float(100 * np.mean(np.linalg.norm(X[ok, :3] - T[ok, :3], axis=1))),
            "att_deg": float(np.rad2deg(np.mean(rotation_angle_between(rotation_from_rpy(X[ok, 3:]),
                                                                         rotation_from_rpy(T[ok, 3:]))))),
            "within_3std": [float(v) for v in within], "seconds": el, "cpu_seconds": cpu}


def case_options(name: str, duration_s: float | None = None) -> tuple[list[str], str]:
    """The simulate options of an :data:`ISSUE18_CASES` case, with ``--duration`` replaced by
    ``duration_s`` when given (not the quasi-static raster's sample count), and its file stem."""
    opts = ISSUE18_CASES[name].split()
    if duration_s is None or "--duration" not in opts:
        return opts, f"issue18_{name}"
    opts[opts.index("--duration") + 1] = f"{duration_s:g}"
    return opts, f"issue18_{name}_{duration_s:g}s"


def issue18(robot, cases, modes, out_dir: Path, duration_s: float | None = None, groups=None) -> dict:
    """Per case: the smoother (and window) with no calibration, with the default
    self-calibration and with the true calibration, side by side; the self-calibration's
    applied groups, delay and mounting errors and its time against the smoother's."""
    from dataclasses import replace as dc_replace

    from cablepose.calibration import self_calibrate
    from cablepose.cli import main as cli_main
    from cablepose.io.logs import read_log

    out = {}
    for name in cases:
        opts, stem = case_options(name, duration_s)
        path = out_dir / f"{stem}.parquet"
        if not path.exists():
            assert cli_main(["simulate", *opts, "--quiet", "--out", str(path)]) == 0
        log = read_log(path, robot)
        # warm-up on the first 2,000 rows (loads the compiled kernels both use), then the
        # uncalibrated smoother and the self-calibration's time beside it, under the same load
        k = min(len(log), 2000)
        short = dc_replace(log, t=log.t[:k], measurements=log.measurements[:k],
                           tensions_n=None if log.tensions_n is None else log.tensions_n[:k],
                           ground_truth=None if log.ground_truth is None else log.ground_truth[:k],
                           out_of_range=None)
        for mode in modes:
            smoother_scores(robot, short, mode)
        self_calibrate(robot, short.t, short.measurements, block_s=0.5, groups=groups)
        first = {mode: smoother_scores(robot, log, mode) for mode in modes}
        t0, c0 = time.perf_counter(), time.process_time()
        sc = self_calibrate(robot, log.t, log.measurements, groups=groups)
        cal_s, cal_cpu = time.perf_counter() - t0, time.process_time() - c0
        true = true_calibration_of(robot, log.metadata)
        sl = group_slices(robot.n_cables)
        from cablepose.calibration.selfcal import attitude_rate_rms_deg_s, default_self_calibration

        att = log.measurements[:, robot.channel_slices()["i"]]
        on, why = default_self_calibration(log.t, "sli", "smooth", att)
        row = {"applied": list(sc.applied), "calibration_s": cal_s, "calibration_cpu_s": cal_cpu,
               "default_run": bool(on), "default_run_why": why,
               "attitude_rate_rms_deg_s": attitude_rate_rms_deg_s(log.t, att),
               "imu_delay_ms": 1e3 * float(sc.calibration.value[sl["imu_delay"]][0]),
               "imu_delay_true_ms": 1e3 * float(true.value[sl["imu_delay"]][0]),
               "mounting_err_deg": [float(v) for v in np.rad2deg(sc.calibration.value[sl["imu"]]
                                                                 - true.value[sl["imu"]])],
               # the AHRS's constant attitude offset (a yaw bias) is one rotation with the mounting to
               # first order: the error against both together
               "mounting_err_with_offset_deg": [float(v) for v in np.rad2deg(
                   sc.calibration.value[sl["imu"]] - true.value[sl["imu"]]
                   - np.asarray(log.metadata["calibration_truth"].get("attitude_offsets_rad", [0.0] * 3)))],
               "groups": {g.group: {"applied": g.applied, "gain": g.heldout_gain, "why": g.reason} for g in sc.groups}}
        for mode in modes:
            row[f"{mode}_none"] = first[mode]
            for label, cal in (("self", sc.calibration), ("true", true)):
                row[f"{mode}_{label}"] = smoother_scores(robot, log, mode, cal)
        row["calibration_over_smoother"] = cal_s / first["smooth"]["seconds"] if "smooth" in first else float("nan")
        row["calibration_over_smoother_cpu"] = (cal_cpu / first["smooth"]["cpu_seconds"] if "smooth" in first
                                                else float("nan"))
        row["simulate"] = " ".join(opts)
        out[stem.removeprefix("issue18_")] = row
        print_issue18(name, row, modes)
    return out


def print_issue18(name, row, modes):
    print(f"\n{name}: applied {', '.join(row['applied']) or 'nothing'}; AHRS delay {row['imu_delay_ms']:.2f} ms "
          f"(true {row['imu_delay_true_ms']:.1f}); mounting error {np.round(row['mounting_err_deg'], 3)} deg "
          f"({np.round(row['mounting_err_with_offset_deg'], 3)} against mounting and AHRS offset); "
          f"calibration {row['calibration_s']:.1f} s ({row['calibration_over_smoother']:.2f}x the uncalibrated "
          f"smoother's time in the same run; CPU {row['calibration_cpu_s']:.2f} s, "
          f"{row['calibration_over_smoother_cpu']:.2f}x the smoother's CPU)")
    print(f"    the pipeline's default run (smooth, window): {'yes' if row['default_run'] else 'no'}: "
          f"{row['default_run_why']}")
    for g, v in row["groups"].items():
        print(f"    {g:12s} {'applied' if v['applied'] else 'not applied'}  gain {v['gain']:+.4g}  {v['why']}")
    for mode in modes:
        n, s_, t_ = (row[f"{mode}_{k}"] for k in ("none", "self", "true"))
        print(f"  {mode:6s} none {n['pos_cm']:.3f} cm / {n['att_deg']:.3f} deg | self {s_['pos_cm']:.3f} / "
              f"{s_['att_deg']:.3f} | true {t_['pos_cm']:.3f} / {t_['att_deg']:.3f} | self/true "
              f"{s_['pos_cm'] / t_['pos_cm']:.3f}x pos, {s_['att_deg'] / t_['att_deg']:.3f}x att | self/none "
              f"{s_['pos_cm'] / n['pos_cm']:.3f}x pos | {mode} {s_['seconds']:.1f} s")
        for k, v in (("none", n), ("self", s_), ("true", t_)):
            print(f"        within 3 std ({k}): " + " ".join(f"{ax} {100 * w:.1f}%" for ax, w in
                                                             zip(("x", "y", "z", "roll", "pitch", "yaw"),
                                                                 v["within_3std"])))


def issue18_monte_carlo(robot, runs: int, base: str, out_dir: Path, groups=None, tag: str = "mc") -> dict:
    """Over ``runs`` seeds of one simulate command: how often each parameter is applied, how
    often an applied one is within 3 reported std of the truth (the AHRS's constant attitude
    offset counts as mounting: to first order they are one rotation), and whether any run
    stopped at an iteration limit and applied something."""
    from cablepose.calibration import self_calibrate
    from cablepose.cli import main as cli_main
    from cablepose.io.logs import read_log

    names = parameter_names(robot.n_cables)
    applied = np.zeros(len(names))
    covered = np.zeros(len(names))
    limit_applied = 0
    all_within = 0
    any_applied = 0
    for seed in range(runs):
        path = out_dir / f"issue18_{tag}_{seed}.parquet"
        if not path.exists():
            assert cli_main(["simulate", *base.split(), "--seed", str(seed), "--quiet", "--out", str(path)]) == 0
        log = read_log(path, robot)
        sc = self_calibrate(robot, log.t, log.measurements, groups=groups)
        true = true_calibration_of(robot, log.metadata).value.copy()
        sl = group_slices(robot.n_cables)
        true[sl["imu"]] += np.asarray(log.metadata["calibration_truth"]["attitude_offsets_rad"])
        cal = sc.calibration
        est = cal.estimated
        if est.any() and not sc.converged:
            limit_applied += 1
        applied += est
        inside = est & (np.abs(cal.value - true) <= 3.0 * cal.std)
        covered += inside
        all_within += bool(np.all(inside[est]))
        any_applied += bool(est.any())
        print(f"  seed {seed}: applied {', '.join(sc.applied) or 'nothing'}; "
              + ", ".join(f"{nm} {v:+.4g} (true {tv:+.4g}, std {sd:.2g})" for nm, v, tv, sd, e in
                          zip(names, cal.value, true, cal.std, est) if e))
    out = {"runs": runs, "command": base, "groups": list(groups) if groups else None,
           "iteration_limit_and_applied": limit_applied,
           # runs in which every estimated parameter is within 3 of its std of the truth (a run
           # that applies nothing counts as within), and runs that applied anything
           "all_estimated_within_3std_fraction": all_within / max(runs, 1), "runs_applying_any": any_applied,
           "applied_fraction": {nm: float(a / runs) for nm, a in zip(names, applied) if a},
           "within_3std_of_applied": {nm: float(c / a) for nm, c, a in zip(names, covered, applied) if a}}
    print(json.dumps(out, indent=1))
    return out


#: --regime-runs: regime -> simulate options without the seed, the shortest logs on which the
#: smoothers' default self-calibration runs (20 s / 1,000 rows; the quasi-static raster: 1,000
#: samples over its hour, where the rate gate keeps it off). Every dynamic regime has the
#: simulator's elastic cables; ``--errors realistic`` everywhere.
REGIME_RUNS = {
    "swing100": "--trajectory swing --rate 100 --duration 20 --errors realistic",
    "swing1k_ahrs100": "--trajectory swing --rate 1000 --duration 20 --ahrs-rate 100 --errors realistic",
    "driven100": "--dynamics --rate 100 --duration 20 --errors realistic",
    "quasi_static": "--samples 1000 --errors realistic",
}
#: what the "cal" variant of every regime adds (the issue's latency and mounting)
REGIME_CAL = "--ahrs-latency-ms 10 --ahrs-mounting-deg -0.6 0.1 0.1"


def memoize_motion() -> None:
    """In this process, integrate each dynamic motion once: the simulator's motion does not
    depend on the seed (only the sensor errors do) nor on the streams' latencies (they sample
    the motion's dense output at t - d), so every seed and both variants of a regime reuse it.
    The logs are the ones ``cablepose simulate`` writes (same seed, same file)."""
    import pickle

    from cablepose.sim import dynamics

    if getattr(dynamics.integrate, "_memoized", False):
        return
    original = dynamics.integrate
    cache: dict = {}

    def fingerprint(v):
        if isinstance(v, np.ndarray):
            return ("array", v.shape, str(v.dtype), v.tobytes())
        if isinstance(v, (list, tuple)):
            return tuple(fingerprint(x) for x in v)
        if isinstance(v, dict):
            return tuple((k, fingerprint(x)) for k, x in sorted(v.items()))
        if hasattr(v, "__dict__"):
            return (type(v).__name__, fingerprint(vars(v)))
        return repr(v)

    def integrate(robot, y0, t_eval, rest, params=None, **kw):
        key = pickle.dumps((robot.name, fingerprint(np.asarray(y0)), fingerprint(np.asarray(t_eval)),
                            fingerprint(rest), fingerprint(params),
                            fingerprint({k: v for k, v in kw.items() if k != "progress"})))
        if key not in cache:
            cache[key] = original(robot, y0, t_eval, rest, params, **kw)
        return cache[key]

    integrate._memoized = True
    dynamics.integrate = integrate


def regime_runs(robot, runs: int, regimes, out_dir: Path, groups, estimator_runs: int, mode: str = "smooth",
                first_seed: int = 0, json_path: Path | None = None) -> dict:
    """``runs`` seeds of each regime x {cal, clean} (:data:`REGIME_RUNS`): per run the
    smoothers' default decision (:func:`default_self_calibration`), the self-calibration with
    ``groups`` (asked for, also where the default is off), whether a solve that stopped at an
    iteration limit reported anything ``estimated``, each estimated parameter's error against
    3 of its std (the AHRS's constant attitude offset counts with the mounting: one rotation to
    first order), and the smoother's mean error uncalibrated / with the default run's
    calibration / with the true calibration. Where the self-calibration applies nothing the
    calibrated smoother is the uncalibrated one (the same log and robot: not re-run); the
    true-calibration smoother runs on the first ``estimator_runs`` seeds of the "cal" variant
    (on "clean" logs the truth is no calibration)."""
    from cablepose.calibration import self_calibrate
    from cablepose.calibration.selfcal import default_self_calibration
    from cablepose.cli import main as cli_main
    from cablepose.io.logs import read_log

    memoize_motion()
    names = parameter_names(robot.n_cables)
    sl = group_slices(robot.n_cables)
    out = {}
    for regime in regimes:
        for variant in ("cal", "clean"):
            base = REGIME_RUNS[regime] + (" " + REGIME_CAL if variant == "cal" else "")
            tag = f"{regime}_{variant}"
            t_start = time.process_time()
            rows = []
            for seed in range(first_seed, first_seed + runs):
                path = out_dir / f"regime_{tag}_{seed}.parquet"
                if not path.exists():
                    assert cli_main(["simulate", *base.split(), "--seed", str(seed), "--quiet", "--out",
                                     str(path)]) == 0
                log = read_log(path, robot)
                att = log.measurements[:, robot.channel_slices()["i"]]
                on, _ = default_self_calibration(log.t, "sli", mode, att)
                t0 = time.process_time()
                sc = self_calibrate(robot, log.t, log.measurements, groups=groups)
                cal_cpu = time.process_time() - t0
                true = true_calibration_of(robot, log.metadata)
                tv = true.value.copy()
                tv[sl["imu"]] += np.asarray(log.metadata["calibration_truth"]["attitude_offsets_rad"])
                cal = sc.calibration
                est = np.asarray(cal.estimated, bool)
                z = np.abs(cal.value - tv) / np.where(cal.std > 0, cal.std, np.inf)
                row = {"seed": seed, "default_on": bool(on), "applied": list(sc.applied), "converged": sc.converged,
                       # a solve that stopped at its iteration limit and reported something estimated
                       "limit_and_estimated": bool(est.any() and (not sc.converged or str(
                           sc.stop_reason).startswith("iteration limit"))),
                       "z": {nm: float(v) for nm, v, e in zip(names, z, est) if e}, "calibration_cpu_s": cal_cpu,
                       # per requested group: applied, held-out gain, its t over the held-out blocks, why
                       "groups": {g.group: [bool(g.applied), float(g.heldout_gain),
                                            float(sc.info.get("heldout_gain_t", {}).get(g.group, float("nan"))),
                                            g.reason] for g in sc.groups},
                       # chi-square of each group's final value against its prior (over its std)
                       "prior_chi2": {g: float(v) for g, v in sc.info.get("prior_chi2", {}).items()}}
                none = smoother_scores(robot, log, mode)
                self_s = smoother_scores(robot, log, mode, cal) if est.any() else none
                row["none"] = [none["pos_cm"], none["att_deg"]]
                row["self"] = [self_s["pos_cm"], self_s["att_deg"]]
                row["default"] = row["self"] if on else row["none"]
                if variant == "cal" and seed - first_seed < estimator_runs:
                    tr = smoother_scores(robot, log, mode, true)
                    row["true"] = [tr["pos_cm"], tr["att_deg"]]
                rows.append(row)
                print(f"  {tag} seed {seed}: default {'on' if on else 'off'}; applied "
                      f"{', '.join(sc.applied) or 'nothing'}; gain/t " +
                      " ".join(f"{g} {v[1]:+.3g}/{v[2]:.2f}" for g, v in row["groups"].items()) + "; chi2 " +
                      " ".join(f"{g} {v:.3g}" for g, v in row["prior_chi2"].items()) + "; z " +
                      " ".join(f"{k} {v:.2f}" for k, v in row["z"].items()) +
                      f"; {mode} none {none['pos_cm']:.3f} cm / {none['att_deg']:.3f} deg, self "
                      f"{self_s['pos_cm']:.3f} / {self_s['att_deg']:.3f}"
                      + (f", true {row['true'][0]:.3f} / {row['true'][1]:.3f}" if "true" in row else "")
                      + f"; calibration {cal_cpu:.1f} s CPU", flush=True)
            out[tag] = summarize_regime(tag, base, rows, mode, time.process_time() - t_start)
            if json_path is not None:  # merged after every regime: a stopped run keeps what it finished
                old = json.loads(json_path.read_text()) if json_path.exists() else {}
                old[tag] = out[tag]
                json_path.write_text(json.dumps(old, indent=1))
    return out


def summarize_regime(tag, base, rows, mode, cpu_s) -> dict:
    """The per-regime figures of :func:`regime_runs` (printed and returned)."""
    runs = len(rows)
    est_runs: dict[str, int] = {}
    covered: dict[str, int] = {}
    for r in rows:
        for nm, z in r["z"].items():
            est_runs[nm] = est_runs.get(nm, 0) + 1
            covered[nm] = covered.get(nm, 0) + int(z <= 3.0)

    def mean(key, k):
        v = [r[key][k] for r in rows if key in r]
        return float(np.mean(v)) if v else float("nan")

    ratios = [max(r["self"][0] / r["none"][0], r["self"][1] / r["none"][1]) for r in rows]
    ratios_default = [max(r["default"][0] / r["none"][0], r["default"][1] / r["none"][1]) for r in rows]
    s = {"runs": runs, "command": base, "mode": mode, "cpu_s": cpu_s,
         "default_on": int(sum(r["default_on"] for r in rows)),
         "applied_any": int(sum(bool(r["applied"]) for r in rows)),
         "limit_and_estimated": int(sum(r["limit_and_estimated"] for r in rows)),
         "estimated_runs": est_runs, "within_3std": {nm: covered[nm] / est_runs[nm] for nm in est_runs},
         "none": [mean("none", 0), mean("none", 1)], "self": [mean("self", 0), mean("self", 1)],
         "default": [mean("default", 0), mean("default", 1)], "true": [mean("true", 0), mean("true", 1)],
         "true_runs": int(sum("true" in r for r in rows)),
         "worst_self_over_none": float(max(ratios)), "worst_default_over_none": float(max(ratios_default)),
         "rows": rows}
    cov = ", ".join(f"{nm} {100 * v:.0f}% of {s['estimated_runs'][nm]}" for nm, v in s["within_3std"].items())
    print(f"\n{tag}: {runs} runs ({cpu_s:.0f} s CPU); default on in {s['default_on']}; self-calibration applied "
          f"something in {s['applied_any']}; iteration-limit and estimated: {s['limit_and_estimated']}")
    print(f"    within 3 std (of the runs estimating it): {cov or 'nothing estimated'}")
    print(f"    {mode} mean error cm / deg: none {s['none'][0]:.3f} / {s['none'][1]:.3f} | self-cal "
          f"{s['self'][0]:.3f} / {s['self'][1]:.3f} | default {s['default'][0]:.3f} / {s['default'][1]:.3f} | true "
          f"{s['true'][0]:.3f} / {s['true'][1]:.3f} ({s['true_runs']} runs)")
    print(f"    worst run, max(pos, att) ratio over none: self-cal {s['worst_self_over_none']:.3f}x, default "
          f"{s['worst_default_over_none']:.3f}x", flush=True)
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=50, help="Monte Carlo runs per regime (default 50)")
    p.add_argument("--regimes", default="swing,driven,quasi_static", help="comma-separated regimes")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of motion per dynamic regime (default 30)")
    p.add_argument("--qs-samples", type=int, default=8000,
                   help="quasi_static: samples over the whole 3650 s eq. 18 raster (default 8000)")
    p.add_argument("--rate", type=float, default=100.0, help="log rate, Hz (default 100)")
    p.add_argument("--sensors", default="sli", help="sensor set (default sli)")
    p.add_argument("--li-runs", type=int, default=5,
                   help="extra quasi-static runs with sensors li (observability check; default 5, 0 = none)")
    p.add_argument("--imu-delay", type=float, default=0.010, help="true AHRS latency, s (default 0.010)")
    p.add_argument("--swivel-delay", type=float, default=0.005, help="true swivel latency, s (default 0.005)")
    p.add_argument("--estimator-runs", type=int, default=3,
                   help="runs per regime in which the smoother and batch DK are scored (default 3)")
    p.add_argument("--oracle-draws", type=int, default=1,
                   help="per scored run: calibrations drawn from N(truth, Cramer-Rao covariance) and scored "
                        "like the estimate (the error ratio at the bound; default 1, 0 = none)")
    p.add_argument("--no-timing", action="store_true", help="skip the 73,891-sample timing")
    p.add_argument("--timing-repeats", type=int, default=2,
                   help="alternating (calibrate, smoother) triples of the timing (default 2)")
    p.add_argument("--timing-only", action="store_true",
                   help="only the 73,891-sample timing, added to the out-dir's calibration.json")
    p.add_argument("--replot", metavar="JSON", default=None, help="only redraw the figure from a calibration.json")
    p.add_argument("--motion-prior-crb", action="store_true",
                   help="on each regime's first run: the Cramer-Rao bound with the smoother's WNOA motion prior "
                        "against the free-pose bound")
    p.add_argument("--no-attribution", action="store_true",
                   help="skip the smoother runs with the true calibration except one group at its estimate")
    p.add_argument("--stage2-ratio", type=float, default=None,
                   help="second stage: observability ratio (posterior std over prior std) instead of the "
                        "package's 0.5; 1.0 = refine the first stage's values wherever the posterior std is "
                        "within the group's absolute limit")
    p.add_argument("--swing-amplitude-deg", type=float, nargs=2, metavar=("ROLL", "PITCH"), default=None,
                   help="swing: rescale the pumping hand's largest roll/pitch targets (default: the schedule's "
                        "36 / 25.6 deg); e.g. 60 45 for a faster swing")
    p.add_argument("--issue18", default=None, metavar="CASES",
                   help="issue 18 only: comma-separated cases of ISSUE18_CASES (or 'all'): smoother error with no "
                        "calibration, the default self-calibration and the true calibration, side by side")
    p.add_argument("--issue18-runs", type=int, default=0,
                   help="issue 18: Monte Carlo over this many seeds of --issue18-base, or of each case of --issue18 "
                        "(at --issue18-duration, with --issue18-groups): coverage of the applied parameters, the "
                        "share of runs with every estimated parameter within 3 std, iteration-limit runs")
    p.add_argument("--issue18-base", default="--trajectory swing --rate 100 --duration 30 --ahrs-latency-ms 10 "
                                             "--ahrs-mounting-deg -0.6 0.1 0.1 --errors realistic",
                   help="simulate options of the --issue18-runs Monte Carlo (without --seed)")
    p.add_argument("--issue18-modes", default="smooth", help="modes for --issue18 (default smooth; e.g. smooth,window)")
    p.add_argument("--issue18-groups", default=None,
                   help="--issue18: the self-calibration's groups (default: --self-calibrate's, "
                        "lengths,swivels,imu,imu_delay; 'default-run' for the groups of the smoothers' default run)")
    p.add_argument("--issue18-duration", type=float, default=None, metavar="S",
                   help="--issue18: simulate the dynamic cases for S seconds instead of the case's own duration")
    p.add_argument("--regime-runs", type=int, default=0, metavar="N",
                   help="issue 18: N seeds of each --regimes of REGIME_RUNS (swing100, swing1k_ahrs100, driven100, "
                        "quasi_static), each with the issue's latency and mounting and with nothing to calibrate: "
                        "iteration-limit runs, 3-std coverage, smoother error none / self-cal / default / true, "
                        "worst ratio (groups: --issue18-groups, default the default run's)")
    p.add_argument("--estimator-runs-true", type=int, default=10, metavar="K",
                   help="--regime-runs: the true-calibration smoother on the first K seeds (default 10)")
    p.add_argument("--regime-json", default="calibration_regimes.json", metavar="NAME",
                   help="--regime-runs: the JSON file (in --out-dir) the summaries are merged into")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--out-dir", default=str(FIG_DIR))
    args = p.parse_args(argv)
    robot = load_robot()
    rng = np.random.default_rng(args.seed)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summaries = []
    regimes = [r.strip() for r in args.regimes.split(",") if r.strip()]
    # stage 1: the quasi-static raster with the default weak prior; stage 2: the dynamic
    # regimes, with the static parameters' prior from stage 1 (the lab's two-step procedure)
    if args.regime_runs:
        from cablepose.calibration.selfcal import DEFAULT_RUN_GROUPS

        groups = DEFAULT_RUN_GROUPS if args.issue18_groups in (None, "default-run") else args.issue18_groups
        names = regimes if args.regimes != "swing,driven,quasi_static" else list(REGIME_RUNS)
        path = out / args.regime_json
        regime_runs(robot, args.regime_runs, names, out, groups, args.estimator_runs_true, first_seed=args.seed,
                    json_path=path)
        print(f"\nwrote {path}")
        return 0
    if args.issue18_runs:
        from cablepose.calibration.selfcal import DEFAULT_RUN_GROUPS

        groups = DEFAULT_RUN_GROUPS if args.issue18_groups == "default-run" else args.issue18_groups
        cases = [c.strip() for c in args.issue18.split(",")] if args.issue18 else [None]
        result = {}
        for case in cases:
            if case is None:
                base, tag = args.issue18_base, "mc"
            else:  # a case of ISSUE18_CASES without its seed, at --issue18-duration
                opts, stem = case_options(case, args.issue18_duration)
                k = opts.index("--seed")
                base, tag = " ".join(opts[:k] + opts[k + 2:]), "mc_" + stem.removeprefix("issue18_")
            print(f"\n{tag}: {args.issue18_runs} runs of simulate {base}")
            result[tag] = issue18_monte_carlo(robot, args.issue18_runs, base, out, groups, tag)
        path = out / "calibration_issue18_mc.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        old.update(result)
        path.write_text(json.dumps(old, indent=1))
        print(f"\nwrote {path}")
        return 0
    if args.issue18:
        cases = list(ISSUE18_CASES) if args.issue18 == "all" else [c.strip() for c in args.issue18.split(",")]
        from cablepose.calibration.selfcal import DEFAULT_RUN_GROUPS

        groups = DEFAULT_RUN_GROUPS if args.issue18_groups == "default-run" else args.issue18_groups
        result = issue18(robot, cases, [m.strip() for m in args.issue18_modes.split(",")], out,
                         args.issue18_duration, groups)
        path = out / "calibration_issue18.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        old.update(result)
        path.write_text(json.dumps(old, indent=1))
        print(f"\nwrote {path}")
        return 0
    if args.timing_only:
        # adds the timing to the out-dir's calibration.json (the Monte Carlo's, when there is one)
        path = out / "calibration.json"
        result = json.loads(path.read_text()) if path.exists() else {"summaries": [], "args": vars(args)}
        result["timing"] = timing(robot, rng, args.sensors, args.timing_repeats)
        result["timing_args"] = vars(args)
        path.write_text(json.dumps(result, indent=1))
        print(f"\nwrote the timing into {path}")
        return 0
    if args.replot:
        result = json.loads(Path(args.replot).read_text())
        plot(result["summaries"], out / "calibration.png")
        print(f"wrote {out / 'calibration.png'}")
        return 0
    stage1_std = None
    if "quasi_static" in regimes:
        s = run_regime(robot, "quasi_static", args, rng)
        print_regime(s)
        summaries.append(s)
        stage1_std = (np.array(s["median_std_estimated_full"]), np.array(s["observable_full"], dtype=bool))
        if args.li_runs > 0:
            li = argparse.Namespace(**{**vars(args), "sensors": "li", "runs": args.li_runs, "estimator_runs": 0})
            s = run_regime(robot, "quasi_static", li, rng)
            print_regime(s)
            summaries.append(s)
    for regime in [r for r in regimes if r != "quasi_static"]:
        s = run_regime(robot, regime, args, rng, stage1_std)
        print_regime(s)
        summaries.append(s)
    result = {"summaries": summaries, "args": vars(args)}
    if not args.no_timing:
        result["timing"] = timing(robot, rng, args.sensors, args.timing_repeats)
    (out / "calibration.json").write_text(json.dumps(result, indent=1))
    plot(summaries, out / "calibration.png")
    print(f"\nwrote {out / 'calibration.json'} and {out / 'calibration.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
