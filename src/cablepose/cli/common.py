"""Options, validation, exit codes and printing shared by the commands.

Nothing here imports numpy, pandas or gtsam at module level: the parser is built before any
heavy import (``cablepose --help`` stays fast).

Exit codes (documented in the README and in ``cablepose --help``):

==== =====================================================================================
0    success
2    bad input: an option, a file, a log, a robot or configuration file (nothing was written)
3    nothing solved: the estimate was written but no row has a pose (solved or from the motion prior)
4    internal error (a bug or a degenerate problem GTSAM refused); ``--debug`` shows why
130  interrupted (Ctrl-C)
==== =====================================================================================
"""

from __future__ import annotations

import argparse
import sys

import cablepose.config as _rules
from cablepose.errors import ConfigError, NothingSolved  # noqa: F401 - re-exported

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_NOTHING_SOLVED = 3
EXIT_INTERNAL = 4
EXIT_FINDINGS = 5  # table written, but a channel was rejected on most rows (a finding: sign, offset, unit...)
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = ("exit codes: 0 success; 2 bad input (option, file, log, robot or config); "
                   "3 nothing solved (table written, no row has a pose); 4 internal error (--debug shows the "
                   "traceback); 5 table written with a finding (a channel rejected on most rows: see the warning); "
                   "130 interrupted")


# ----------------------------------------------------------------------------- option types
def _argtype(rule, name: str):
    """An argparse type from a :mod:`cablepose.config` value rule (one rule for flags, TOML
    values and Python keywords)."""

    def convert(text):
        try:
            return rule(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = name
    convert.__doc__ = rule.__doc__
    return convert


finite_float = _argtype(_rules.finite_float, "finite_float")
positive_float = _argtype(_rules.positive_float, "positive_float")
nonnegative_float = _argtype(_rules.nonnegative_float, "nonnegative_float")
positive_int = _argtype(_rules.positive_int, "positive_int")
nonnegative_int = _argtype(_rules.nonnegative_int, "nonnegative_int")
condition_limit = _argtype(_rules.condition_limit, "condition_limit")
calibration_file = _argtype(_rules.calibration_file, "calibration_file")
calibration_groups = _argtype(_rules.calibration_groups, "calibration_groups")


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (exit code 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ----------------------------------------------------------------------------- shared groups
def add_termination_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("termination (iteration termination conditions ITC 1-5: 1 iteration limit, 2 step, "
                                 "3 gradient, 4 residual norm, 5 every residual inside its threshold)")
    g.add_argument("--itc", choices=["A", "B"], default="B",
                   help="stopping set: A = ITCs 1-4 (the paper's Algorithm 1: stop when the residual norm is below "
                        "--residual-norm-tol), B = ITCs 1-3 and 5 (Algorithm 2: stop when every residual is inside "
                        "--k-sigma times its sensor's sigma; default)")
    g.add_argument("--k-sigma", type=positive_float, default=3.0,
                   help="set B: per-residual thresholds T_r,i = k * sigma_i of the robot file (> 0, default 3)")
    g.add_argument("--residual-norm-tol", type=positive_float, default=1e-8,
                   help="set A: T_||r||, the residual-norm threshold (m and rad; > 0, default 1e-8)")
    g.add_argument("--max-iterations", type=positive_int, default=100,
                   help="T_k, the iteration limit (>= 1, default 100)")
    g.add_argument("--step-tol", type=nonnegative_float, default=1e-4,
                   help="T_||dzeta||, the step-norm threshold (rad and m; >= 0, default 1e-4)")
    g.add_argument("--grad-tol", type=nonnegative_float, default=1e-4,
                   help="T_||grad f||, the gradient-norm threshold (>= 0, default 1e-4)")
    g.add_argument("--max-condition", type=condition_limit, default=1e6,
                   help="whitened-Jacobian condition number above which a sample is rank deficient (> 1, default 1e6)")


def solved_mask(frame):
    """Rows with a solution of their own readings (the table's ``solved`` column)."""
    from cablepose.pipeline import solved_mask as _solved  # the pipeline loads numpy: after parsing

    return _solved(frame)


def print_summary(frame, elapsed_s, truth=None, out=None) -> None:
    """Counts per status, flagged rows and, with the truth, the errors over the solved rows
    (and over the precise ones when some solved rows are imprecise)."""
    import numpy as np

    from cablepose.io.estimates import error_summary
    from cablepose.pipeline import IMPRECISE

    out = sys.stdout if out is None else out
    n = len(frame)
    print(f"{n} samples in {elapsed_s:.2f} s ({1e3 * elapsed_s / max(n, 1):.3f} ms per sample)", file=out)
    for status, c in frame["status"].value_counts().items():
        print(f"  {status:24s} {c}", file=out)
    solved = solved_mask(frame)
    print(f"  {'solved':24s} {int(solved.sum())}", file=out)
    flags = frame["flags"].fillna("").astype(str) if "flags" in frame.columns else None
    if flags is not None:
        flagged = int((flags != "").sum())
        if flagged:
            print(f"  {'rows with flags':24s} {flagged}", file=out)
    if truth is None:
        return
    X = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(dtype=float)
    imprecise = (flags.str.contains(IMPRECISE, regex=False).to_numpy() if flags is not None
                 else np.zeros(n, dtype=bool))
    groups = [("solved", solved)]
    if (solved & imprecise).any():
        groups.append(("precise solved", solved & ~imprecise))
    for label, rows in groups:
        est = np.where(rows[:, None], X, np.nan)
        s = error_summary(est, truth)
        if not s["solved"]:
            print(f"errors vs ground truth: no {label} sample to compare", file=out)
            continue
        print(f"errors vs ground truth over {s['solved']} {label} samples: position mean {s['mean_pos_cm']:.3f} cm, "
              f"max {s['max_pos_cm']:.3f} cm; orientation mean {s['mean_ori_deg']:.3f} deg, max "
              f"{s['max_ori_deg']:.3f} deg", file=out)


# ----------------------------------------------------------------------------- progress
#: ``[True]`` when this process is the command's own (``cablepose ...``, ``python -m
#: cablepose``: :func:`cablepose.cli.main` called on ``sys.argv``), set by the entry point
OWN_PROCESS = [False]


def progress_printer(quiet: bool, tty: bool | None = None):
    """The progress printer: one line per stage on stderr. A message ending in ``"\r"`` (a
    compile tick, the heartbeat, the pending start-up text) is transient: on a terminal it
    rewrites one status line, cleared before the next line; into a file or a pipe it is not
    written (the heartbeat writes sparse full lines there instead). ``say.finish()`` clears an
    open status line (before an error message)."""
    if quiet:
        return None
    from cablepose.firstrun import is_terminal

    tty = is_terminal(sys.stderr) if tty is None else tty
    state = {"open": False}

    def say(msg: str) -> None:
        if msg.endswith("\r"):
            if tty:
                print("\r\033[K" + msg[:-1], end="", file=sys.stderr, flush=True)
                state["open"] = True
            return
        finish()
        print(msg, file=sys.stderr, flush=True)

    def finish() -> None:
        if state["open"]:
            print("\r\033[K", end="", file=sys.stderr, flush=True)
            state["open"] = False

    say.finish = finish  # type: ignore[attr-defined]
    return say


def pending(say, text: str) -> None:
    """Show ``text`` as the terminal's transient status line before the first stage line (the
    heartbeat's ``say.pending``; nothing with another printer or in a file or pipe)."""
    show = getattr(say, "pending", None)
    if show is not None:
        show(text)


def load_solvers(say, what: str, modules: tuple[str, ...] = ()) -> None:
    """The command line's heavy imports, each announced on the terminal's status line first
    (``say``: the heartbeat's printer, or None with ``--quiet``):
    numpy, GTSAM (its extension module holds the GIL while it initializes, about a second under
    load, so the heartbeat thread cannot speak during it; the line just before it can), pandas
    and the pipeline, then ``modules`` (the mode's solver, with numba). Then ``gc.freeze()``:
    the million objects of these modules leave the garbage collector's oldest generation, so a
    full collection (which holds the GIL: over a second under load during a first run's numba
    compile) walks only what the run itself made. The command line's process only: a program
    that imports cablepose (or calls :func:`cablepose.cli.main` with its own arguments, as the
    tests do) keeps its own collector: only when :data:`OWN_PROCESS` says the process is the
    command's."""
    import gc
    import importlib

    pending(say, f"{what}: loading numpy")
    import numpy  # noqa: F401

    pending(say, f"{what}: loading GTSAM")
    import gtsam  # noqa: F401

    pending(say, f"{what}: loading pandas and the pipeline")
    import cablepose.pipeline  # noqa: F401

    for name in modules:
        pending(say, f"{what}: loading {name}")
        importlib.import_module(name)
    if OWN_PROCESS[0]:
        from cablepose.firstrun import FREEZE_AFTER_COMPILE

        gc.freeze()
        FREEZE_AFTER_COMPILE[0] = True
    pending(say, f"{what}: checking the inputs")
