"""``cablepose evaluate EST [--truth LOG]``: score an estimate table against ground truth.

The truth comes from the log the estimate was made from (recorded in its provenance) unless
``--truth`` names another log. Reports evo's APE and RPE (see :mod:`cablepose.evaluation`),
per-axis errors, counts per status, optionally the time offset between estimate and truth.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cablepose.cli.common import ConfigError, positive_float


def _match_truth(t_est, t_truth, truth):
    """Truth rows at the estimate's stamps (exact match to 1e-9 s); NaN where absent."""
    import numpy as np

    t_est = np.asarray(t_est, dtype=float)
    t_truth = np.asarray(t_truth, dtype=float)
    if t_truth.shape == t_est.shape and np.array_equal(t_truth, t_est):
        return np.asarray(truth, dtype=float)
    out = np.full((t_est.size, 6), np.nan)
    idx = np.clip(np.searchsorted(t_truth, t_est), 0, max(t_truth.size - 1, 0))
    for cand in (idx, np.clip(idx - 1, 0, None)):
        hit = np.abs(t_truth[cand] - t_est) <= 1e-9 * np.maximum(1.0, np.abs(t_est))
        out[hit] = truth[cand[hit]]
    return out


def load_estimate_and_truth(est_path, truth_path=None, robot_path=None, log_format=None, units=None,
                            need_truth=True):
    """(estimate frame, truth (N, 6) on the estimate's rows or None, truth stamps, the log used)."""
    from cablepose.io.logs import read_log, read_table
    from cablepose.io.provenance import read_provenance
    from cablepose.models.robot import load_robot

    est_path = Path(est_path)
    prov = read_provenance(est_path)
    frame = read_table(est_path)
    missing = [c for c in ("t", "x", "y", "z", "roll", "pitch", "yaw", "status") if c not in frame.columns]
    if missing:
        raise ConfigError(f"{est_path}: not an estimate table (missing columns {', '.join(missing)})")
    from_provenance = truth_path is None
    if truth_path is None:
        src = (prov.get("log") or {}).get("path")
        if src is None:
            if not need_truth:
                return frame, None, None, None
            raise ConfigError(f"{est_path}: no provenance names its log; give the truth with --truth LOG")
        truth_path = src
        if log_format is None and units is None:
            log_format = (prov.get("log_format") or {}).get("path")
            units = prov.get("units")
    if robot_path is None:
        robot_path = (prov.get("robot") or {}).get("path")
    if not Path(truth_path).exists():
        raise ConfigError(f"{truth_path}: no such file (the truth log of {est_path}; give another with --truth)")
    recorded = (prov.get("log") or {}).get("sha256") if from_provenance else None
    if recorded is not None:
        from cablepose.files import file_sha256

        if file_sha256(truth_path) != recorded:  # the log was rewritten since: its truth is not this estimate's
            raise ConfigError(f"{truth_path}: changed since {est_path} was made from it (SHA-256 differs from the "
                              f"one its provenance recorded); give the truth log with --truth")
    robot = load_robot(robot_path)
    log = read_log(truth_path, robot, units=units, log_format=log_format)
    if log.ground_truth is None:
        if not need_truth:
            return frame, None, None, str(truth_path)
        raise ConfigError(f"{truth_path}: no ground truth columns (gt_x, gt_y, gt_z, gt_roll, gt_pitch, gt_yaw)")
    truth = _match_truth(frame["t"].to_numpy(), log.t, log.ground_truth)
    return frame, truth, log.t, str(truth_path)


def _rpe_spec(text: str):
    units = ("frames", "m", "s")
    for u in units:
        if text.endswith(u) and text[: -len(u)].strip():
            v = text[: -len(u)].strip()
            try:
                val = float(v)
            except ValueError:
                break
            import math

            if not math.isfinite(val) or val <= 0:
                break
            return val, u
    raise ConfigError(f"--rpe {text!r}: expected a delta with a unit, e.g. 1s, 0.5m or 10frames (> 0)")


def _print_report(r: dict, out=None) -> None:
    out = sys.stdout if out is None else out
    def line(label, s, unit):
        if not s["count"]:
            return f"  {label:16s} (no rows)"
        return (f"  {label:16s} rmse {s['rmse']:.4f}  mean {s['mean']:.4f}  median {s['median']:.4f}  "
                f"std {s['std']:.4f}  max {s['max']:.4f} {unit}")

    print(f"{r['rows']} rows; evaluated {r['rows_evaluated']} solved rows with truth "
          f"({r['rows_without_truth']} rows without truth)", file=out)
    for k, v in r["status_counts"].items():
        print(f"  {k:24s} {v}", file=out)
    if r.get("flagged_rows"):
        print(f"  {'rows with flags':24s} {r['flagged_rows']}", file=out)
    print("absolute pose error (APE):", file=out)
    print(line("position", r["ape"]["position_cm"], "cm"), file=out)
    print(line("orientation", r["ape"]["orientation_deg"], "deg"), file=out)
    for k, s in r["ape_per_axis_abs"].items():
        name, unit = k.rsplit("_", 1)
        print(line(f"|{name}|", s, unit), file=out)
    for key, label in (("ape_prior_rows", "rows with a pose from the motion prior (bridged, prior_only)"),
                       ("ape_poorly_determined_rows", "poorly determined rows (pose kept, 3 std beyond the limit)")):
        if key in r:
            p = r[key]
            print(f"{label}: {p['rows']}, not in the APE above:", file=out)
            print(line("position", p["position_cm"], "cm"), file=out)
            print(line("orientation", p["orientation_deg"], "deg"), file=out)
    for e in r["rpe"]:
        print(f"relative pose error (RPE), delta {e['delta']:g} {e['unit']}, {e['pairs']} pairs:", file=out)
        print(line("translation", e["translation_cm"], "cm"), file=out)
        print(line("rotation", e["rotation_deg"], "deg"), file=out)
    if "time_offset" in r:
        o = r["time_offset"]
        print(f"time offset: {1e3 * o['estimate_s']:+.2f} ms (the estimate at t matches the truth at t + offset; "
              f"position rmse there {o['rmse_at_offset_cm']:.4f} cm){' - applied' if o['applied'] else ' - not applied'}",
              file=out)


def cmd_evaluate(args) -> int:
    from cablepose.io.atomic import check_output_path

    from cablepose.io.provenance import meta_path, read_provenance

    rpes = [_rpe_spec(s) for s in (args.rpe or ["1s"])]
    # never over an input: the estimate, its provenance sidecar, the truth log (and its sidecar),
    # the robot and log-format files; checked before any work
    source = (read_provenance(args.estimate).get("log") or {}).get("path")  # the estimate's own log
    inputs = [args.estimate, meta_path(args.estimate), args.robot, args.log_format, source,
              source and meta_path(source)]
    if args.truth:
        inputs += [args.truth, meta_path(args.truth)]
    if args.plot:
        check_output_path(args.plot, suffixes=(".png",), inputs=inputs, option="--plot")
    if args.json_out:
        check_output_path(args.json_out, suffixes=(".json",), inputs=inputs + [args.plot], option="--json-out")
    frame, truth, t_truth, src = load_estimate_and_truth(args.estimate, args.truth, args.robot, args.log_format,
                                                         args.units)
    if args.json_out:  # the truth log named by the provenance is an input too
        check_output_path(args.json_out, suffixes=(".json",), inputs=[src, meta_path(src)], option="--json-out")
    if args.plot:
        check_output_path(args.plot, suffixes=(".png",), inputs=[src, meta_path(src)], option="--plot")
    from cablepose.evaluation import evaluate_frame

    ev = evaluate_frame(frame, truth, rpes, time_offset=args.time_offset, max_offset_s=args.max_offset,
                        apply_time_offset=args.apply_time_offset)
    report = {"estimate": str(args.estimate), "truth": src, **ev.report}
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True, default=float))
    else:
        _print_report(report)
    if args.json_out:
        from cablepose.io.atomic import atomic_path

        with atomic_path(args.json_out) as tmp:
            tmp.write_text(json.dumps(report, indent=2, sort_keys=True, default=float) + "\n")
        if not args.json:
            print(f"wrote {args.json_out}")
    if args.plot:
        from cablepose.plots import plot_evaluation

        plot_evaluation(frame, ev, args.plot, title=f"evaluation of {Path(args.estimate).name} against {Path(src).name}")
        if not args.json:
            print(f"wrote {args.plot}")
    return exit_code(frame, str(args.estimate))


def exit_code(frame, what: str) -> int:
    """The rule ``estimate``, ``evaluate`` and ``export`` share (:func:`cablepose.pipeline.run_summary`):
    :class:`NothingSolved` (exit 3) when no row has a pose, else warnings on stderr and 0."""
    import sys

    from cablepose.errors import NothingSolved
    from cablepose.pipeline import run_summary

    code, warnings = run_summary(frame, what)
    if code == 3:
        raise NothingSolved(warnings[0])
    for w in warnings:
        print(f"cablepose: warning: {w}", file=sys.stderr)
    return code


def add_parser(sub) -> None:
    e = sub.add_parser("evaluate", help="score an estimate table against ground truth (APE, RPE, per status)",
                       description="Absolute and relative pose errors (evo's definitions) of an estimate table "
                                   "against the ground truth of its log, per-axis errors and counts per status.")
    e.add_argument("estimate", help="estimate table (.csv or .parquet) written by cablepose estimate")
    e.add_argument("--truth", default=None, metavar="LOG",
                   help="log with ground-truth columns gt_x .. gt_yaw (default: the log the estimate was made "
                        "from, as its provenance records)")
    e.add_argument("--robot", default=None, help="robot TOML for reading the truth log (default: the estimate's)")
    e.add_argument("--log-format", default=None, metavar="TOML", help="log-format file of the truth log")
    e.add_argument("--units", default=None, metavar="KEY=UNIT,...", help="units of the truth log (as for estimate)")
    e.add_argument("--rpe", action="append", default=None, metavar="DELTA",
                   help="relative-error delta with unit: seconds (1s), metres of true path (0.5m) or frames "
                        "(10frames); repeat for several (default 1s)")
    e.add_argument("--time-offset", action="store_true",
                   help="also estimate the time offset between estimate and truth (reported, not applied)")
    e.add_argument("--apply-time-offset", action="store_true",
                   help="estimate the time offset and score against the truth shifted by it")
    e.add_argument("--max-offset", type=positive_float, default=0.5,
                   help="time-offset search range +-S seconds (> 0, default 0.5)")
    e.add_argument("--json", action="store_true", help="print the report as JSON (for scripts)")
    e.add_argument("--json-out", default=None, metavar="FILE", help="also write the JSON report to FILE (.json)")
    e.add_argument("--plot", default=None, metavar="PNG",
                   help="plot the evaluation: APE over time with rmse/mean/max, its CDF, per-axis errors, status strip")
    e.set_defaults(func=cmd_evaluate)
