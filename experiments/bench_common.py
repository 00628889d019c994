"""Helpers shared by the benchmark scripts (fault_matrix, smoothing_regimes, bench_all).

- :func:`use_revision`: run a script against the package as committed at a git revision (e.g.
  today's main before a change) instead of the working tree: the revision is exported to
  ``/tmp/cablepose_revs/<sha>`` and the script re-executes itself with that folder first on
  ``PYTHONPATH`` (the editable install's finder comes after ``sys.path``). The simulator's fault
  injection (``cablepose.sim.faults``) is overlaid from the working tree when the revision lacks it.
- :func:`run_child`: run a command in a child process; wall time and the child's own peak RSS
  (``os.wait4``, i.e. ``getrusage(RUSAGE_CHILDREN)`` restricted to that child);
  :func:`child_usage` also gives the child's CPU seconds.
- :func:`is_ok`: whether an estimate table's status string is a solution (``Status.ok``).
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REV_ROOT = Path("/tmp/cablepose_revs")
_ENV = "CABLEPOSE_BENCH_REV"


def resolve_revision(rev: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), "rev-parse", rev], capture_output=True, text=True,
                          check=True).stdout.strip()


def export_revision(rev: str) -> Path:
    """The package of git revision ``rev`` as an importable folder (``<dir>/cablepose``)."""
    sha = resolve_revision(rev)
    dest = REV_ROOT / sha
    if (dest / "cablepose" / "__init__.py").exists():
        _overlay(sha, dest / "cablepose")
        return dest
    tmp = REV_ROOT / f".{sha}.{os.getpid()}"
    tmp.mkdir(parents=True, exist_ok=True)
    blob = subprocess.run(["git", "-C", str(REPO), "archive", sha, "src/cablepose", "factors", "data"],
                          capture_output=True, check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(tmp, filter="data")
    pkg = tmp / "src" / "cablepose"
    (tmp / "factors").rename(pkg / "factors")
    (tmp / "data").rename(pkg / "data")
    _overlay(sha, pkg)
    pkg.rename(tmp / "cablepose")
    (tmp / "src").rmdir()
    try:
        tmp.rename(dest)
    except OSError:  # another run exported it meanwhile
        pass
    return dest


def _overlay(sha: str, pkg: Path) -> None:
    """Copy the working tree's fault injection into an exported revision that lacks it."""
    listed = subprocess.run(["git", "-C", str(REPO), "ls-tree", "--name-only", sha, "src/cablepose/sim/faults.py"],
                            capture_output=True, text=True).stdout.strip()
    if not listed:
        (pkg / "sim" / "faults.py").write_text((REPO / "src" / "cablepose" / "sim" / "faults.py").read_text())


def revision_env(rev: str) -> dict:
    """Environment for a child process that imports the package of ``rev``."""
    env = dict(os.environ)
    path = str(export_revision(rev))
    env["PYTHONPATH"] = path + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env[_ENV] = resolve_revision(rev)
    return env


def use_revision(rev: str | None) -> None:
    """Re-execute this script on the package of ``rev`` (no-op when ``rev`` is None or already done)."""
    if rev is None or os.environ.get(_ENV):
        return
    env = revision_env(rev)
    argv = [sys.executable, sys.argv[0]] + sys.argv[1:]
    sys.stdout.flush()
    os.execve(sys.executable, argv, env)


def simulate_truth(simulate, *args, legacy_truth: bool = False, **kwargs):
    """``simulate(*args, **kwargs)``; ``legacy_truth``: the commanded equilibrium as the truth,
    pushing cables and all (``simulate(slack=False)``), which is what a package from before the
    slack-cable simulator simulates anyway. Use it to compare a revision's estimators with the
    working tree's on the same logs (``--rev`` runs the revision's simulator too)."""
    import inspect

    if legacy_truth and "slack" in inspect.signature(simulate).parameters:
        kwargs["slack"] = False
    return simulate(*args, **kwargs)


def profile_child(child_code: str, log: str, env: dict, top: int, sort: str) -> dict:
    """Run a profiling child (``python -c child_code LOG TOP SORT``, which prints one line
    ``JSON{...}``) in ``env``; returns that dict (the profile scripts' shared runner)."""
    p = subprocess.run([sys.executable, "-c", child_code, log, str(top), sort], env=env, capture_output=True,
                       text=True)
    if p.returncode:
        raise SystemExit(p.stderr[-2000:])
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("JSON"))
    return json.loads(line[4:])


def baseline_envs(folders) -> dict:
    """{"now": this environment, "base": the first folder's package first on PYTHONPATH, "base2": ...}."""
    envs = {"now": dict(os.environ)}
    for i, folder in enumerate(folders):
        env = dict(os.environ)
        env["PYTHONPATH"] = str(Path(folder).resolve()) + (
            os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        envs["base" if i == 0 else f"base{i + 1}"] = env
    return envs


def package_description() -> str:
    import cablepose

    rev = os.environ.get(_ENV)
    where = Path(cablepose.__file__).parent
    if rev:
        return f"cablepose {cablepose.__version__} at revision {rev[:10]} ({where})"
    try:
        head = resolve_revision("HEAD")[:10]
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--", "src", "factors", "data"],
                               capture_output=True, text=True).stdout.strip()
    except (subprocess.CalledProcessError, FileNotFoundError):
        head, dirty = "?", ""
    return f"cablepose {cablepose.__version__}, working tree at {head}{' + uncommitted changes' if dirty else ''} ({where})"


def run_child(cmd, env=None, timeout=None, cwd=None):
    """Run ``cmd``; returns (exit code or -signal, stdout, stderr, wall seconds, peak RSS MB of the child)."""
    u = child_usage(cmd, env=env, timeout=timeout, cwd=cwd)
    return u["rc"], u["stdout"], u["stderr"], u["wall_s"], u["peak_mb"]


def child_usage(cmd, env=None, timeout=None, cwd=None) -> dict:
    """Run ``cmd``; a dict: ``rc`` (exit code or -signal), ``stdout``, ``stderr``, ``wall_s``,
    ``cpu_s`` (the child's own user + system CPU seconds, all its threads; ``os.wait4``) and
    ``peak_mb`` (its peak RSS). On a loaded machine the CPU seconds vary much less than the wall
    time (a run waiting for a core does not count), so paired comparisons report both."""
    import tempfile

    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, cwd=cwd)
        deadline = None if timeout is None else t0 + timeout
        while True:
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if deadline is not None and time.perf_counter() > deadline:
                p.kill()
                pid, status, ru = os.wait4(p.pid, 0)
                break
            time.sleep(0.01)
        seconds = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return {"rc": p.returncode, "stdout": out.read().decode(errors="replace"),
                "stderr": err.read().decode(errors="replace"), "wall_s": seconds,
                "cpu_s": ru.ru_utime + ru.ru_stime, "peak_mb": ru.ru_maxrss / 1024.0}


def is_ok(status: str) -> bool:
    from cablepose.solvers.termination import Status

    try:
        return Status(status).ok
    except ValueError:
        return False


def has_pose_status(status: str) -> bool:
    from cablepose.solvers.termination import Status

    try:
        s = Status(status)
    except ValueError:
        return False
    return getattr(s, "has_pose", s.ok)


def markdown_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)
