"""``cablepose info FILE``: the provenance of a log or an estimate table."""

from __future__ import annotations

import json


def _describe(meta: dict) -> list[str]:
    lines = []
    if meta.get("kind") == "estimate":
        lines.append(f"estimate table made by cablepose {meta.get('cablepose_version')} at {meta.get('created_utc')}")
        if meta.get("command"):
            lines.append("command:     " + " ".join(meta["command"]))
        log = meta.get("log") or {}
        lines.append(f"log:         {log.get('path')} (sha256 {str(log.get('sha256'))[:16]}...)")
        rob = meta.get("robot") or {}
        lines.append(f"robot:       {rob.get('name')} {rob.get('path') or ''} (sha256 {str(rob.get('sha256'))[:16]}...)")
        lines.append(f"mode:        {meta.get('mode')}, sensors {meta.get('sensors')}")
        lines.append("termination: " + ", ".join(f"{k}={v}" for k, v in (meta.get("termination") or {}).items()))
        if meta.get("prior"):
            lines.append("prior:       " + ", ".join(f"{k}={v}" for k, v in meta["prior"].items()))
        for key in ("calibration", "units", "log_format", "config_file", "solver_note"):
            if meta.get(key):
                lines.append(f"{key + ':':13s}{meta[key]}")
        lines.append(f"rows:        {meta.get('rows')}; " + ", ".join(f"{k} {v}" for k, v in (meta.get("status_counts") or {}).items()))
    elif meta:
        lines.append(f"log written by cablepose {meta.get('cablepose_version', '?')}")
        for key in ("robot_name", "robot_file", "robot_sha256", "seed", "errors_file", "trajectory", "kind"):
            if key in meta:
                lines.append(f"{key + ':':14s}{meta[key] if not isinstance(meta[key], dict) else json.dumps(meta[key])}")
    return lines


def cmd_info(args) -> int:
    from cablepose.io.logs import read_table
    from cablepose.io.provenance import read_provenance

    meta = read_provenance(args.file)
    if args.json:
        print(json.dumps(meta, indent=2, sort_keys=True))
        return 0
    frame = read_table(args.file)
    print(f"{args.file}: {len(frame)} rows, {frame.shape[1]} columns: {', '.join(map(str, frame.columns[:14]))}"
          + (", ..." if frame.shape[1] > 14 else ""))
    if not meta:
        print("no provenance recorded (not written by cablepose, or re-saved by another tool)")
        return 0
    for line in _describe(meta):
        print(line)
    print("(--json prints the full record, including the effective configuration)")
    return 0


def add_parser(sub) -> None:
    e = sub.add_parser("info", help="print the provenance of a log or estimate table",
                       description="What produced a table: version, command line, robot file hash, log hash, "
                                   "sensors, mode, termination, prior, calibration and the full configuration.")
    e.add_argument("file", help="estimate table or log (.csv with its .meta.json, or .parquet)")
    e.add_argument("--json", action="store_true", help="print the whole provenance record as JSON")
    e.set_defaults(func=cmd_info)
