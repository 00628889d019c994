"""Start-up calibration over simulated sessions (issue 18 item 7).

Each run simulates a start-up session (:func:`cablepose.sim.startup.startup_session`: the
prototype driven through K static poses, a dwell at each, logged at 10 Hz with the realistic
errors, lengths and swivels relative to the power-on pose), calibrates it with
:func:`cablepose.calibration.startup_calibration` (what ``calibrate --startup`` runs, default
groups) from a first-pose guess ``--offset-m`` away in a random direction and rotated by
``--offset-deg`` about a random axis, and then runs ``estimate --calibration`` (the API, mode
dk) on the relative log. Reported per K:

- the 3-std coverage of every offset (runs with |estimate - truth| <= 3 std, of the runs where
  it is estimated) and the largest |z|;
- the start sensitivity (largest spread over the starts that reached the minimum) beside the
  median std, and how many of the starts reached it;
- the delays reported ``estimated`` (must be 0) and the groups held at their prior;
- rows kept by ``estimate --calibration``: rows out / rows in, rows with a range flag, rows solved.

    python experiments/startup_calibration.py --runs 50
    python experiments/startup_calibration.py --runs 5 --poses 8 --dwell 2
    python experiments/startup_calibration.py --runs 20 --previous   # the same-run baseline

The error-free simulation and the solve are deterministic per seed.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def random_guess(truth0: np.ndarray, offset_m: float, offset_deg: float, rng) -> np.ndarray:
    """The true first pose moved by ``offset_m`` in a random direction and rotated by
    ``offset_deg`` about a random axis (xyz, rpy in rad)."""
    from scipy.spatial.transform import Rotation

    d = rng.normal(size=3)
    d *= offset_m / np.linalg.norm(d)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R0 = Rotation.from_euler("xyz", truth0[3:])
    R = R0 * Rotation.from_rotvec(np.deg2rad(offset_deg) * axis)
    return np.concatenate([truth0[:3] + d, R.as_euler("xyz")])


def previous_method(robot, t, Z, guess, groups):
    """The start-up calibration before the static dwells (the same-run baseline): the offsets'
    prior centred on the first row's readings at the guess (std 20 cm / 20 deg), ``calibrate``
    on every row, the delay groups dropped, and a group it did not determine held and the
    others solved again (what ``calibrate --startup`` did)."""
    from cablepose.calibration import calibrate
    from cablepose.calibration.params import Calibration, default_prior, group_slices
    from cablepose.models.calibration import static_model
    from cablepose.models.rotations import rotation_from_rpy, wrap_angle

    n = robot.n_cables
    first = np.flatnonzero(np.isfinite(Z[:, :2 * n]).all(axis=1))[0]
    prior = default_prior(robot)
    h0 = static_model(robot, rotation_from_rpy(guess[None, 3:]), guess[None, :3], np.zeros(3 * n + 5), False)[0][0]
    sl = group_slices(n)
    pv, ps = prior.prior_value.copy(), prior.prior_std.copy()
    pv[sl["lengths"]] = Z[first, :n] - h0[:n]
    pv[sl["swivels"]] = wrap_angle(Z[first, n:2 * n] - h0[n:2 * n])
    ps[sl["lengths"]] = 0.2
    ps[sl["swivels"]] = np.deg2rad(20.0)
    pr = Calibration(n, pv, ps, np.zeros(pv.size, bool), pv.copy(), ps.copy(), {"source": "start-up guess"})
    groups = tuple(g for g in groups if not g.endswith("_delay"))
    res = calibrate(robot, t, Z, groups=groups, prior=pr)
    held = [g for g in groups if not res.calibration.estimated[sl[g]].all()]
    if held and len(held) < len(groups):
        res = calibrate(robot, t, Z, groups=tuple(g for g in groups if g not in held), prior=pr)
        res.calibration.info["held_at_prior_groups"] = held
    res.calibration.info["start_sensitivity"] = {}
    res.calibration.info["startup"] = {"starts_at_minimum": 1, "starts": 1, "low_tension_swivels_left_out": 0}
    return res


def one_run(robot, errors, k: int, seed: int, args, folder: Path) -> dict:
    from cablepose.api import estimate
    from cablepose.calibration import startup_calibration, write_calibration
    from cablepose.calibration.params import group_slices
    from cablepose.models.rotations import wrap_angle
    from cablepose.sim.simulate import save_simulation
    from cablepose.sim.startup import startup_session

    n = robot.n_cables
    sim = startup_session(robot, k, errors, seed=seed, dwell_s=args.dwell, rate_hz=args.rate)
    tr = sim.metadata["calibration_truth"]
    truth = np.concatenate([tr["length_offsets_m"], tr["swivel_offsets_rad"]])
    guess = random_guess(sim.truth[0], args.offset_m, args.offset_deg, np.random.default_rng(10_000 + seed))
    t0 = time.perf_counter()
    tensions = None if args.no_tensions else sim.tensions_n  # calibrate --startup passes the log's tau columns
    if args.previous:
        res = previous_method(robot, sim.t, sim.measurements, guess, args.groups.split(","))
    else:
        res = startup_calibration(robot, sim.t, sim.measurements, guess, groups=args.groups.split(","),
                                  tensions_n=tensions)
    seconds = time.perf_counter() - t0
    cal = res.calibration
    sl = group_slices(n)
    off = np.r_[np.arange(sl["lengths"].start, sl["lengths"].stop), np.arange(sl["swivels"].start, sl["swivels"].stop)]
    err = cal.value[off] - truth
    err[n:] = wrap_angle(err[n:])
    z = err / cal.std[off]
    est = cal.estimated[off]
    delays = int(cal.estimated[sl["imu_delay"]].sum() + cal.estimated[sl["swivel_delay"]].sum())
    sens = np.array([cal.info["start_sensitivity"].get(nm, np.nan) for nm in np.array(cal.names)[off]])
    out = {"k": k, "seed": seed, "z": z, "est": est, "std": cal.std[off], "err": err, "sens": sens,
           "delays": delays, "held": tuple(cal.info.get("held_at_prior_groups") or ()),
           "starts_at_min": cal.info["startup"]["starts_at_minimum"], "starts": cal.info["startup"]["starts"],
           "seconds": seconds, "rows": len(sim), "low": cal.info["startup"]["low_tension_swivels_left_out"]}
    if args.no_estimate:
        return out
    log = folder / f"startup_{k}_{seed}.parquet"
    calf = folder / f"startup_{k}_{seed}.toml"
    save_simulation(robot, sim, log)
    write_calibration(calf, cal, robot)
    frame = estimate(str(log), mode="dk", calibration=str(calf))
    flags = frame["flags"].astype(str) if "flags" in frame else None
    out.update({"rows_out": len(frame), "range_rows": int(flags.str.contains("range:").sum()) if flags is not None
                else 0, "solved": int(frame["solved"].sum()) if "solved" in frame else -1})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--poses", default="8,27", help="static pose counts, comma separated (default 8,27)")
    ap.add_argument("--dwell", type=float, default=2.0, help="dwell at each pose (s; default 2)")
    ap.add_argument("--rate", type=float, default=10.0, help="log rate (Hz; default 10, the lab's)")
    ap.add_argument("--offset-m", type=float, default=0.15, help="start guess distance from the truth (m)")
    ap.add_argument("--offset-deg", type=float, default=10.0, help="start guess rotation from the truth (deg)")
    ap.add_argument("--errors", default="realistic")
    ap.add_argument("--groups", default="lengths,swivels,imu,imu_delay",
                    help="groups asked for (default: calibrate's default groups)")
    ap.add_argument("--no-estimate", action="store_true", help="skip estimate --calibration (faster)")
    ap.add_argument("--no-tensions", action="store_true",
                    help="no measured tensions (the statics at the solved poses find the low-tension swivels)")
    ap.add_argument("--previous", action="store_true",
                    help="the baseline: the start-up calibration before the static dwells (every row, one start)")
    ap.add_argument("--low-tension-n", type=float, default=None,
                    help="override cablepose.calibration.startup.LOW_TENSION_N (0: keep every swivel reading)")
    args = ap.parse_args()
    from cablepose.models.robot import load_robot
    from cablepose.sim.errors import load_errors

    robot = load_robot(None)
    errors = load_errors(robot, args.errors)
    if args.low_tension_n is not None:
        import cablepose.calibration.startup as su

        su.LOW_TENSION_N = args.low_tension_n
    print(f"start-up sessions: {args.runs} runs per pose count, {args.errors} errors, {args.rate:g} Hz, dwell {args.dwell:g} s, "
          f"guess {args.offset_m * 100:g} cm / {args.offset_deg:g} deg off, groups {args.groups}, "
          f"{'no tensions' if args.no_tensions else 'measured tensions'}")
    with tempfile.TemporaryDirectory() as tmp:
        for k in (int(v) for v in args.poses.split(",")):
            runs = [one_run(robot, errors, k, seed, args, Path(tmp)) for seed in range(args.runs)]
            Z = np.array([r["z"] for r in runs])
            E = np.array([r["est"] for r in runs])
            S = np.array([r["std"] for r in runs])
            SENS = np.array([r["sens"] for r in runs])
            n = robot.n_cables
            names = [f"l{i + 1}" for i in range(n)] + [f"sigma{i + 1}" for i in range(n)]
            print(f"\n## {k} static poses ({runs[0]['rows']} rows per session; calibration "
                  f"{np.median([r['seconds'] for r in runs]):.2f} s median)")
            ERR = np.array([r["err"] for r in runs])
            print("| offset | estimated | within 3 std | max abs z | rms error | median std | median start sensitivity |")
            print("|---|---|---|---|---|---|---|")
            for j, nm in enumerate(names):
                e = E[:, j]
                cov = np.mean(np.abs(Z[e, j]) <= 3.0) if e.any() else np.nan
                unit, f = ("mm", 1e3) if j < n else ("deg", np.rad2deg(1.0))
                sens = np.nanmedian(SENS[e, j]) if np.isfinite(SENS[e, j]).any() else np.nan
                rms = np.sqrt(np.mean(ERR[e, j] ** 2)) if e.any() else np.nan
                print(f"| {nm} | {e.sum()}/{len(runs)} | {100 * cov:.0f}% | {np.max(np.abs(Z[e, j]), initial=0):.2f} | "
                      f"{rms * f:.3g} {unit} | {np.median(S[e, j]) * f:.3g} {unit} | {sens * f:.2g} {unit} |")
            allcov = np.mean(np.abs(Z[E]) <= 3.0) if E.any() else np.nan
            print(f"all offsets: {100 * allcov:.1f}% within 3 std ({int(E.sum())} estimated of {E.size}); "
                  f"worst offset {100 * min(np.mean(np.abs(Z[E[:, j], j]) <= 3) for j in range(2 * n)):.0f}%")
            print(f"low-tension swivel readings left out: {sum(r['low'] for r in runs)} in {len(runs)} runs")
            print(f"delays reported estimated: {sum(r['delays'] for r in runs)}; held at prior: "
                  f"{sorted({g for r in runs for g in r['held']})} in "
                  f"{sum(bool(r['held']) for r in runs)} runs; starts at the minimum: "
                  f"{min(r['starts_at_min'] for r in runs)}-{max(r['starts_at_min'] for r in runs)} of "
                  f"{runs[0]['starts']}")
            if not args.no_estimate:
                print(f"estimate --calibration: rows out = rows in in {sum(r['rows_out'] == r['rows'] for r in runs)}"
                      f"/{len(runs)} runs; range-flagged rows {sum(r['range_rows'] for r in runs)}; solved "
                      f"{sum(r['solved'] for r in runs)} of {sum(r['rows'] for r in runs)} rows")


if __name__ == "__main__":
    main()
