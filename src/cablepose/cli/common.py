"""Options and printing shared by the commands."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _add_termination_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("termination (SPEC section 4)")
    g.add_argument("--itc", choices=["A", "B"], default="B",
                   help="stopping set: A = ITCs 1-4 (Algorithm 1), B = ITCs 1-3 and 5 (Algorithm 2; default)")
    g.add_argument("--k-sigma", type=float, default=3.0,
                   help="set B: per-residual thresholds T_r,i = k * sigma_i of the robot file (default 3)")
    g.add_argument("--residual-norm-tol", type=float, default=1e-8, help="set A: T_||r|| (m and rad; default 1e-8)")
    g.add_argument("--max-iterations", type=int, default=100, help="T_k (default 100)")
    g.add_argument("--step-tol", type=float, default=1e-4, help="T_||dzeta|| (default 1e-4)")
    g.add_argument("--grad-tol", type=float, default=1e-4, help="T_||grad f|| (default 1e-4)")
    g.add_argument("--max-condition", type=float, default=1e6,
                   help="whitened-Jacobian condition number above which a sample is rank deficient (default 1e6)")


def _termination(args, robot):
    from cablepose.solvers.termination import set_a, set_b

    common = dict(max_iterations=args.max_iterations, step_tol=args.step_tol, grad_tol=args.grad_tol,
                  max_condition=args.max_condition)
    if args.itc == "A":
        return set_a(args.residual_norm_tol, **common)
    return set_b(robot, args.k_sigma, **common)


def _initial(args) -> np.ndarray:
    from cablepose.solvers.termination import PAPER_INITIAL_GUESS

    guess = PAPER_INITIAL_GUESS.copy()
    if args.initial_xyz_m is not None:
        guess[:3] = args.initial_xyz_m
    if args.initial_rpy_deg is not None:
        guess[3:] = np.deg2rad(args.initial_rpy_deg)
    return guess


def _print_summary(frame, elapsed_s, truth=None, out=None) -> None:
    from cablepose.io.estimates import error_summary

    out = sys.stdout if out is None else out
    n = len(frame)
    counts = frame["status"].value_counts()
    print(f"{n} samples in {elapsed_s:.2f} s ({1e3 * elapsed_s / max(n, 1):.3f} ms per sample)", file=out)
    for status, c in counts.items():
        print(f"  {status:24s} {c}", file=out)
    if truth is not None:
        est = frame[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
        s = error_summary(est, truth)
        print(
            f"errors vs ground truth over {s['solved']} solved samples: position mean {s['mean_pos_cm']:.3f} cm, "
            f"max {s['max_pos_cm']:.3f} cm; orientation mean {s['mean_ori_deg']:.3f} deg, max {s['max_ori_deg']:.3f} deg",
            file=out,
        )


