"""``cablepose export FILE --format tum|kitti|csv --out PATH``: trajectories for evo.

FILE is an estimate table (its solved rows are exported) or a log (its ground truth is
exported). ``--truth-out`` also writes the truth of the estimate's log on exactly the same rows,
so that evo's KITTI mode (no stamps) compares the right poses.
"""

from __future__ import annotations

import sys
from pathlib import Path

from cablepose.cli.common import ConfigError

_SUFFIXES = {"tum": (".tum", ".txt"), "kitti": (".kitti", ".txt"), "csv": (".csv",)}


def cmd_export(args) -> int:
    import numpy as np

    from cablepose.cli.evaluate import load_estimate_and_truth
    from cablepose.io.atomic import check_output_path
    from cablepose.io.export import write_trajectory
    from cablepose.io.logs import read_table

    from cablepose.io.provenance import meta_path, read_provenance

    sfx = _SUFFIXES[args.format]
    source = (read_provenance(args.file).get("log") or {}).get("path")  # an estimate's own log: never written
    inputs = [args.file, meta_path(args.file), args.truth, args.truth and meta_path(args.truth), args.robot,
              args.log_format, source, source and meta_path(source)]
    check_output_path(args.out, suffixes=sfx, inputs=inputs, option="--out")
    if args.truth_out:
        check_output_path(args.truth_out, suffixes=sfx, inputs=inputs + [args.out], option="--truth-out")
        if Path(args.truth_out).resolve() == Path(args.out).resolve():
            raise ConfigError("--truth-out and --out are the same file")
    head = read_table(args.file)
    is_estimate = "status" in head.columns and "x" in head.columns
    if not is_estimate:  # a log: export its ground truth
        if args.truth_out or args.truth:
            raise ConfigError(f"{args.file} is a log, not an estimate table: --truth/--truth-out do not apply")
        from cablepose.io.logs import read_log
        from cablepose.models.robot import load_robot

        log = read_log(args.file, load_robot(args.robot), units=args.units, log_format=args.log_format)
        if log.ground_truth is None:
            raise ConfigError(f"{args.file}: neither an estimate table (no status column) nor a log with ground truth")
        n = write_trajectory(args.out, log.t, log.ground_truth, args.format)
        print(f"wrote {args.out}: {n} poses of the ground truth of {args.file} "
              f"({len(log) - n} rows without truth left out)")
        return 0
    from cablepose.pipeline import has_pose_mask, solved_mask

    frame, truth, _, src = load_estimate_and_truth(args.file, args.truth, args.robot, args.log_format, args.units,
                                                   need_truth=bool(args.truth_out))
    X = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    rows = solved_mask(frame) if args.rows == "solved" else has_pose_mask(frame)
    keep = rows & np.isfinite(X).all(axis=1)
    if args.truth_out:
        keep &= np.isfinite(truth).all(axis=1)
    X = np.where(keep[:, None], X, np.nan)
    t = frame["t"].to_numpy(dtype=float)
    n = write_trajectory(args.out, t, X, args.format)
    print(f"wrote {args.out}: {n} poses ({len(frame) - n} of {len(frame)} rows left out: "
          f"{'not solved' if args.rows == 'solved' else 'no pose'}{' or no truth' if args.truth_out else ''})")
    if args.truth_out:
        T = np.where(keep[:, None], truth, np.nan)
        m = write_trajectory(args.truth_out, t, T, args.format)
        print(f"wrote {args.truth_out}: {m} poses of the truth of {src} on the same rows")
    from cablepose.cli.evaluate import exit_code

    if n == 0 and has_pose_mask(frame).any():
        print(f"cablepose: warning: {args.file}: no {args.rows} row to export; --rows with-pose exports the rows "
              "with a pose", file=sys.stderr)
    return exit_code(frame, str(args.file))


def add_parser(sub) -> None:
    e = sub.add_parser("export", help="write an estimate (or a log's truth) as TUM, KITTI or CSV for evo",
                       description="Export the solved poses of an estimate table, or the ground truth of a log, "
                                   "as an evo-compatible trajectory file. Rows without a pose are left out and "
                                   "counted; stamps keep nanosecond digits.")
    e.add_argument("file", help="estimate table, or a log with ground truth (.csv or .parquet)")
    e.add_argument("--format", required=True, choices=["tum", "kitti", "csv"],
                   help="tum: 'stamp tx ty tz qx qy qz qw' (.tum/.txt); kitti: 3x4 [R|t] per line, no stamps "
                        "(.kitti/.txt); csv: EuRoC layout, ns stamps, quaternion w first (.csv)")
    e.add_argument("--out", required=True, help="file to write")
    e.add_argument("--truth-out", default=None, metavar="PATH",
                   help="estimate only: also write the truth on the same rows (needed for KITTI)")
    e.add_argument("--truth", default=None, metavar="LOG",
                   help="log with the ground truth for --truth-out (default: the estimate's own log)")
    e.add_argument("--rows", choices=["solved", "with-pose"], default="solved",
                   help="solved: rows with a solved status (default); with-pose: also the smoothers' bridged and "
                        "prior_only rows")
    e.add_argument("--robot", default=None, help="robot TOML for reading a log (default: the shipped prototype)")
    e.add_argument("--log-format", default=None, metavar="TOML", help="log-format file of the log")
    e.add_argument("--units", default=None, metavar="KEY=UNIT,...", help="units of the log (as for estimate)")
    e.set_defaults(func=cmd_export)
