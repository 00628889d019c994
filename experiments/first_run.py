"""First run of each mode on a fresh install: total time and the longest silence.

    python experiments/first_run.py --baseline-rev main --samples 2000 --verbose

For each mode and each package (the working tree, and ``--baseline-rev`` exported from git), one
``python -m cablepose estimate LOG --mode M --out OUT`` (mode ``demo``: ``python -m cablepose
demo``, the README's first command) in a fresh process with an empty numba cache
(``NUMBA_CACHE_DIR`` a new temporary folder, so every kernel compiles), then a second run on
that cache. Its stdout and stderr are a terminal (a pseudo-terminal, as a user at a shell sees
them; ``--pipe``: pipes, as a script or a log file does) and are read as they come (progress
bars and status lines included): the figures are the wall time, the longest stretch with no
output at all (from the start, between two outputs, or from the last output to the process's
end), and whether "compiling kernels (first run only)" was said. The machine is shared: read
the same-run ratios.
"""

from __future__ import annotations

import argparse
import errno
import os
import selectors
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import markdown_table, package_description, revision_env  # noqa: E402

MODES = ("dk", "batch", "window", "smooth", "demo")
CLI = [sys.executable, "-m", "cablepose"]


def _terminal():
    """A pseudo-terminal pair (master, slave) of 120 columns (tqdm reads the width)."""
    import fcntl
    import pty
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    return master, slave


def _read(fd: int) -> bytes:
    try:
        return os.read(fd, 65536)
    except OSError as exc:  # a pseudo-terminal's master reads EIO once the child closed it
        if exc.errno == errno.EIO:
            return b""
        raise


def timed_run(argv, env, pipe: bool = False) -> dict:
    """Run ``argv`` (stdout and stderr one terminal, or two pipes); wall seconds, the longest
    silence (s) and the whole output."""
    t0 = time.perf_counter()
    if pipe:
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        fds = [p.stdout.fileno(), p.stderr.fileno()]
    else:
        master, slave = _terminal()
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=env)
        os.close(slave)
        fds = [master]
    sel = selectors.DefaultSelector()
    for fd in fds:
        sel.register(fd, selectors.EVENT_READ)
    last, longest, text, first = t0, 0.0, [], None
    where = ("start", "")
    open_streams = len(fds)
    while open_streams:
        for key, _ in sel.select(timeout=0.05):
            chunk = _read(key.fd)
            now = time.perf_counter()
            if not chunk:
                sel.unregister(key.fd)
                open_streams -= 1
                continue
            piece = chunk.decode(errors="replace")
            if now - last > longest:
                longest = now - last
                where = ("".join(text)[-80:], piece[:80])
            first = now - t0 if first is None else first
            last = now
            text.append(piece)
    rc = p.wait()
    end = time.perf_counter()
    if not pipe:
        os.close(master)
    out = "".join(text)
    if end - last > longest:
        longest, where = end - last, (out[-80:], "end")
    return {"rc": rc, "seconds": end - t0, "silence": longest, "first_output": first,
            "notice": "compiling kernels (first run only)" in out, "output": out, "where": where}


def make_log(samples: int, path: Path) -> Path:
    if path.exists():
        return path
    from cablepose.models.robot import load_robot
    from cablepose.sim.errors import load_errors
    from cablepose.sim.simulate import save_simulation, simulate
    from cablepose.sim.trajectories import paper_trajectory

    robot = load_robot()
    save_simulation(robot, simulate(robot, paper_trajectory(samples=samples), load_errors(robot, "realistic"),
                                    seed=1), path)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", default=None, help="git revision of 'before' (default: only the working tree)")
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--out", default=None, help="markdown file for the table")
    ap.add_argument("--verbose", action="store_true", help="print where each run's longest silence was")
    ap.add_argument("--pipe", action="store_true",
                    help="stdout and stderr are pipes (default: a terminal, as a user at a shell sees the run)")
    ap.add_argument("--baseline-only", action="store_true",
                    help="measure only --baseline-rev (e.g. while the working tree is being edited)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="first_run_"))
    log = make_log(args.samples, Path(tempfile.gettempdir()) / f"first_run_{args.samples}.parquet")
    packages = [] if args.baseline_only and args.baseline_rev else [("now", dict(os.environ))]
    if args.baseline_rev:
        packages.insert(0, (args.baseline_rev, revision_env(args.baseline_rev)))
    rows = []
    print(package_description(), flush=True)
    for mode in args.modes.split(","):
        for label, env in packages:
            cache = tempfile.mkdtemp(prefix="numba_", dir=tmp)
            e = dict(env, NUMBA_CACHE_DIR=cache)
            out = tmp / f"{mode}_{label}.parquet"
            if mode == "demo":
                argv = [*CLI, "demo", "--samples", str(args.samples)]
            else:
                argv = [*CLI, "estimate", str(log), "--mode", mode, "--out", str(out)]
            first = timed_run(argv, e, args.pipe)
            second = timed_run(argv, e, args.pipe)
            rows.append([mode, label, f"{first['seconds']:.1f} s", f"{first['silence']:.1f} s",
                         "yes" if first["notice"] else "no", f"{second['seconds']:.1f} s",
                         f"{second['silence']:.1f} s", str(first["rc"])])
            print(" | ".join(rows[-1]), flush=True)
            if args.verbose:
                for name, run in (("first", first), ("second", second)):
                    before, after = run["where"]
                    print(f"  {name} run's longest silence: after {before!r} until {after!r}", flush=True)
    table = markdown_table(["mode", "package", "first run", "longest silence", "compile notice", "second run",
                            "its longest silence", "exit"], rows)
    text = (f"First run with an empty numba cache, {args.samples}-sample realistic log, "
            f"output to {'pipes' if args.pipe else 'a terminal'}, load {os.getloadavg()[0]:.1f}, "
            f"`{' '.join(sys.argv)}`\n\n{table}\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
