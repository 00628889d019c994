"""Shared setup of the experiment scripts: the simulated eq. 18 log of the paper's size."""

from __future__ import annotations

import subprocess
import sys
import time
import types
from pathlib import Path

from cablepose.models.robot import load_robot
from cablepose.sim.errors import load_errors
from cablepose.sim.simulate import simulate
from cablepose.sim.trajectories import Trajectory, paper_trajectory

PAPER_N = 73891


def paper_log(samples: int = PAPER_N, errors: str = "table3_gaussian", seed: int = 1, rate_hz: float | None = None):
    """(robot, simulation): the eq. 18 raster with ``samples`` samples (the paper's N by default,
    i.e. about 20.24 Hz at 1 cm/s), or the first ``samples`` at ``rate_hz`` when given."""
    robot = load_robot()
    t0 = time.perf_counter()
    if rate_hz is None:
        tr = paper_trajectory(samples=samples)
    else:
        full = paper_trajectory(rate_hz=rate_hz)
        tr = Trajectory(full.t[:samples], full.controlled[:samples], full.description)
    sim = simulate(robot, tr, load_errors(robot, errors), seed=seed)
    rate = tr.description["rate_hz"]
    print(f"simulated {len(sim)} samples of the eq. 18 path at {rate:.2f} Hz with {errors} errors "
          f"(seed {seed}) in {time.perf_counter() - t0:.1f} s")
    return robot, sim


def module_at(commit: str, path: str, name: str) -> types.ModuleType:
    """The module file ``path`` (e.g. ``src/cablepose/solvers/batch.py``) as committed at
    ``commit``, loaded as a module of its own named ``name`` (it imports today's package): the
    same-run baseline of the benchmarks."""
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "show", f"{commit}:{path}"], cwd=root, check=True,
                         capture_output=True, text=True).stdout
    mod = types.ModuleType(name)
    mod.__file__ = f"<{commit}:{Path(path).name}>"
    sys.modules[name] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod
