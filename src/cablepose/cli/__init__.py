"""Command line: ``cablepose estimate | evaluate | export | info | simulate | demo | calibrate``.

One module per command. Only the module of the command being run is imported, and numpy,
pandas and gtsam are imported after the arguments are parsed, so ``cablepose --help`` is fast.
Inputs and outputs are SI; degrees appear only in options named ``..._deg``.

Every error at this boundary is one line on stderr with an exit code (see
:mod:`cablepose.cli.common`): 2 bad input, 3 nothing solved, 4 internal error, 130 Ctrl-C.
``--debug`` (anywhere on the command line) also prints the traceback.
"""

from __future__ import annotations

import importlib
import sys

from cablepose.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_CODES_HELP,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_NOTHING_SOLVED,
    OWN_PROCESS,
    NothingSolved,
    Parser,
)
from cablepose.errors import InputError

EXIT_BROKEN_PIPE = 141

__all__ = ["main", "console_main", "build_parser", "COMMANDS"]

#: (command, module, one-line help). The module has ``add_parser(subparsers)``.
COMMANDS = (
    ("estimate", "cablepose.cli.estimate", "estimate the pose of every sample of one or more logs"),
    ("evaluate", "cablepose.cli.evaluate", "score an estimate table against ground truth (APE, RPE, per status)"),
    ("export", "cablepose.cli.export", "write an estimate (or a log's truth) as TUM, KITTI or CSV for evo"),
    ("info", "cablepose.cli.info", "print the provenance of a log or estimate table"),
    ("simulate", "cablepose.cli.simulate", "simulate a log of the robot along a path"),
    ("demo", "cablepose.cli.demo", "simulate a short noisy run of the prototype, estimate it, print the errors"),
    ("calibrate", "cablepose.cli.calibrate", "estimate sensor offsets, AHRS bias and latencies from a log"),
    ("serve", "cablepose.cli.serve", "answer measurement packets with poses in real time (UDP or JSON lines)"),
    ("robot", "cablepose.cli.robot", "check a robot file: validate it, print its workspace and conditioning"),
)


def _available():
    import importlib.util

    return [c for c in COMMANDS if importlib.util.find_spec(c[1]) is not None]


def _add_debug(p) -> None:
    if not any("--debug" in a.option_strings for a in p._actions):
        p.add_argument("--debug", action="store_true", help="on an error, also print the Python traceback")


def build_parser(command: str | None = "*") -> Parser:
    """The parser. ``command="*"`` (default) builds every command (imports them all); a command
    name builds only that one's options and ``None`` none (the others are listed with their
    one-line help: what ``cablepose --help`` needs, without importing any command)."""
    from cablepose import __version__

    p = Parser(prog="cablepose", description="Pose estimation for underactuated cable-driven parallel robots. It implements "
                           "Gabaldo, Ida, Carricato, Pose-estimation methods for underactuated cable-driven parallel "
                           "robots, Mech. Mach. Theory 199 (2024) 105690 ('the paper' in the commands' help: its "
                           "eq. 18 path, Table 3 sensor errors, Algorithms 1 and 2).",
               epilog=EXIT_CODES_HELP)
    p.add_argument("--version", action="version", version=f"cablepose {__version__}")
    _add_debug(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    for name, module, help_text in _available():
        if command == "*" or command == name:
            importlib.import_module(module).add_parser(sub)
            sp = sub.choices[name]
            if sp.epilog is None:
                sp.epilog = EXIT_CODES_HELP
            _add_debug(sp)
        else:
            sub.add_parser(name, help=help_text)
    return p


def _command_of(argv) -> str | None:
    names = {c[0] for c in COMMANDS}
    for a in argv:
        if a in names:
            return a
        if not a.startswith("-"):
            return None
    return None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _traceback() -> None:
    import traceback

    traceback.print_exc()


def _quiet_broken_pipe() -> int:
    """stdout's reader went away (``cablepose info EST | head``): end quietly. Further writes
    to stdout (and the interpreter's flush at exit) go to /dev/null."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # pragma: no cover - no real stdout
        pass
    return EXIT_BROKEN_PIPE


def main(argv=None) -> int:
    """Run one command; the exit code. Exit 2 only for the input layer's own errors
    (:class:`cablepose.errors.InputError` and argparse usage errors), 3 when no row has a pose,
    4 for anything else ("internal error, please report"), 130 on Ctrl-C; a broken stdout pipe
    ends quietly (141, as a process killed by SIGPIPE). ``argv=None``: ``sys.argv`` and the
    process is the command's (the heavy imports are then frozen out of the garbage collector,
    :func:`cablepose.cli.common.load_solvers`); a list: a call inside a program that goes on."""
    if argv is None:  # the process's own command line: the process is the command's
        OWN_PROCESS[0] = True
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser(_command_of(argv))
        args = parser.parse_args(argv)
        cmd = argv.index(args.command) if args.command in argv else -1
        args._argv = argv[cmd + 1:]  # the command's own arguments (for --config, provenance)
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except SystemExit as exc:  # argparse (--help, --version, usage errors)
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else EXIT_BAD_INPUT)
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except KeyboardInterrupt:
        if debug:
            _traceback()
        print("cablepose: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except NothingSolved as exc:
        if debug:
            _traceback()
        print(f"cablepose: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_NOTHING_SOLVED
    except InputError as exc:
        if debug:
            _traceback()
        print(f"cablepose: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - the boundary: anything else is a bug, one line, exit 4
        if debug:
            _traceback()
        text = _one_line(exc)
        if "Indeterminate linear system" in text or "Indeterminant linear system" in text:
            print("cablepose: internal error: GTSAM: indeterminate linear system (some pose or variable is not "
                  "determined by the measurements and the prior; try --sensors with more sensors, a stronger "
                  "prior or --mode dk)" + ("" if debug else "; --debug shows the traceback"), file=sys.stderr)
            return EXIT_INTERNAL
        print(f"cablepose: internal error, please report: {type(exc).__name__}: {text}"
              + ("" if debug else " (--debug shows the traceback)"), file=sys.stderr)
        return EXIT_INTERNAL


def console_main() -> None:
    """The program's entry (the ``cablepose`` console script and ``python -m cablepose``): run
    :func:`main` on ``sys.argv``, flush stdout and stderr, and end the process at once with its
    exit code (``os._exit``). Every file the command writes is complete and closed before
    :func:`main` returns; what is skipped is the interpreter's teardown of numpy, pandas, GTSAM
    and numba (module and object finalization, a silent second or more under load after the
    last line). Never call it from a program that goes on: use :func:`main`, which returns."""
    import os

    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken stream: nothing more to say
            pass
    os._exit(code if isinstance(code, int) and 0 <= code <= 255 else 1)


if __name__ == "__main__":  # pragma: no cover
    console_main()
