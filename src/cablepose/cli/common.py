"""Options, validation, exit codes and printing shared by the commands.

Nothing here imports numpy, pandas or gtsam at module level: the parser is built before any
heavy import (``cablepose --help`` stays fast).

Exit codes (documented in the README and in ``cablepose --help``):

==== =====================================================================================
0    success
2    bad input: an option, a file, a log, a robot or configuration file (nothing was written)
3    nothing solved: the estimate was written but no row has a solved pose
4    internal error (a bug or a degenerate problem GTSAM refused); ``--debug`` shows why
130  interrupted (Ctrl-C)
==== =====================================================================================
"""

from __future__ import annotations

from cablepose.errors import ConfigError, NothingSolved  # noqa: F401 - re-exported

import argparse
import math
import sys

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_NOTHING_SOLVED = 3
EXIT_INTERNAL = 4
EXIT_FINDINGS = 5  # table written, but a channel was rejected on most rows (a finding: sign, offset, unit...)
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = ("exit codes: 0 success; 2 bad input (option, file, log, robot or config); "
                   "3 nothing solved (table written, no row solved); 4 internal error (--debug shows the "
                   "traceback); 5 table written with a finding (a channel rejected on most rows: see the warning); "
                   "130 interrupted")


# ----------------------------------------------------------------------------- option types
def _number(text, what: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number ({what})") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number ({what})")
    return v


def finite_float(text) -> float:
    """A finite float (refuses nan, inf)."""
    return _number(text, "expected a finite value")


def positive_float(text) -> float:
    """A finite float > 0."""
    v = _number(text, "expected a finite value > 0")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def nonnegative_float(text) -> float:
    """A finite float >= 0."""
    v = _number(text, "expected a finite value >= 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def _integer(text) -> int:
    if isinstance(text, bool):
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
    if isinstance(text, int):
        return text
    try:
        return int(str(text).strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def positive_int(text) -> int:
    """An integer >= 1."""
    v = _integer(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= 1")
    return v


def nonnegative_int(text) -> int:
    """An integer >= 0."""
    v = _integer(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= 0")
    return v


def condition_limit(text) -> float:
    """A finite condition-number limit > 1."""
    v = _number(text, "expected a finite value > 1")
    if v <= 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 1 (a condition number)")
    return v


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (exit code 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ----------------------------------------------------------------------------- shared groups
def _add_termination_options(p: argparse.ArgumentParser) -> None:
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


def _termination(args, robot):
    from cablepose.solvers.termination import set_a, set_b

    common = dict(max_iterations=args.max_iterations, step_tol=args.step_tol, grad_tol=args.grad_tol,
                  max_condition=args.max_condition)
    if args.itc == "A":
        return set_a(args.residual_norm_tol, **common)
    return set_b(robot, args.k_sigma, **common)


def _initial(args):
    import numpy as np

    from cablepose.solvers.termination import PAPER_INITIAL_GUESS

    guess = PAPER_INITIAL_GUESS.copy()
    if args.initial_xyz_m is not None:
        guess[:3] = args.initial_xyz_m
    if args.initial_rpy_deg is not None:
        guess[3:] = np.deg2rad(args.initial_rpy_deg)
    return guess


def solved_mask(frame):
    """Rows whose status is a solution (``Status.ok``)."""
    from cablepose.solvers.termination import SUCCESS

    ok = {s.value for s in SUCCESS}
    return frame["status"].astype(str).isin(ok).to_numpy()


def _print_summary(frame, elapsed_s, truth=None, out=None) -> None:
    from cablepose.io.estimates import error_summary

    out = sys.stdout if out is None else out
    n = len(frame)
    counts = frame["status"].value_counts()
    print(f"{n} samples in {elapsed_s:.2f} s ({1e3 * elapsed_s / max(n, 1):.3f} ms per sample)", file=out)
    for status, c in counts.items():
        print(f"  {status:24s} {c}", file=out)
    if "flags" in frame.columns:
        flagged = int((frame["flags"].fillna("").astype(str) != "").sum())
        if flagged:
            print(f"  {'rows with flags':24s} {flagged}", file=out)
    if truth is not None:
        import numpy as np

        est = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy().copy()
        est[~solved_mask(frame)] = np.nan
        s = error_summary(est, truth)
        if not s["solved"]:
            print("errors vs ground truth: no solved sample to compare", file=out)
            return
        print(
            f"errors vs ground truth over {s['solved']} solved samples: position mean {s['mean_pos_cm']:.3f} cm, "
            f"max {s['max_pos_cm']:.3f} cm; orientation mean {s['mean_ori_deg']:.3f} deg, max {s['max_ori_deg']:.3f} deg",
            file=out,
        )


def check_solved(frame, what: str) -> None:
    """Raise :class:`NothingSolved` when no row is solved; warn on stderr when fewer than half are."""
    n = len(frame)
    k = int(solved_mask(frame).sum())
    if n and k == 0:
        counts = ", ".join(f"{s} {c}" for s, c in frame["status"].value_counts().items())
        raise NothingSolved(f"{what}: no row solved ({n} rows: {counts})")
    if n and k < 0.5 * n:
        print(f"cablepose: warning: {what}: only {k} of {n} rows solved ({100 * k / n:.1f}%)", file=sys.stderr)
