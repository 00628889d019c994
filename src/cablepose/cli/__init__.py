"""Command line: ``cablepose estimate | simulate | demo``, one module per command.

Inputs and outputs are SI; degrees appear only in options named ``..._deg``.
"""

from __future__ import annotations

import argparse
import sys

from cablepose.models.robot import RobotFileError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from cablepose import __version__
    from cablepose.cli import demo, estimate, simulate

    p = argparse.ArgumentParser(prog="cablepose", description="Pose estimation for underactuated cable robots")
    p.add_argument("--version", action="version", version=f"cablepose {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for module in (estimate, simulate, demo):
        module.add_parser(sub)
    return p


def main(argv=None) -> int:
    from cablepose.io.logs import LogFormatError
    from cablepose.sim.errors import ErrorConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (RobotFileError, LogFormatError, ErrorConfigError, ValueError, FileNotFoundError) as exc:
        print(f"cablepose: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
