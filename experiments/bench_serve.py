"""Benchmark of ``cablepose serve`` (issue 22): a separate client process replays a log at 1 kHz over
UDP on loopback and records every reply.

Log: the swing (winches locked, free two-axis swing) simulated at 1 kHz, lengths and swivels on
every row, the AHRS at 100 Hz and 10 ms behind the encoders (``--errors`` table3_gaussian by
default; ``realistic`` for SPEC section 10). Runs, each with a fresh server and client process:

- ``dk``: the default estimator (per-sample DK, as ``estimate --mode dk``, each stream's last
  reading held for 1.5 of its periods, ``--hold-ms auto``, its sigma grown with its age) with the
  default scheduling of server and client alike (SCHED_FIFO 80 where permitted, no memory lock:
  a 1 kHz controller runs as a real-time task, and the example client does by default);
- ``dk_normal``: the same with the client under the normal scheduler (its ``--no-realtime``);
- ``nort``: server and client with ``--no-realtime`` (the normal scheduler; with ``--baseline-rev``
  a revision from before the SCHED_FIFO default runs its default there);
- ``nohold``: DK with ``--hold-ms 0`` (a missing reading is missing, as in ``estimate``: 9 rows
  in 10 have no AHRS);
- ``arrive``: DK holding the last AHRS reading for 11 ms and using it as it arrives;
- ``comp``: the same with the 10 ms AHRS delay declared: the reading is moved to the encoders'
  time by the motion model and the pose predicted to the control instant;
- ``window``: the fixed-lag window (lag 0.2 s; one compiled call per packet,
  serve/window_stream.py; its in-process time stage by stage, with a same-run baseline
  revision: experiments/profile_window_stream.py; beside ``SlidingWindow.add``:
  experiments/bench_window_stream.py);
- ``delay``: the default with the AHRS delay declared (``--delay-ms attitude=10``);
- ``gcon``: DK with the cyclic GC left on (``--gc on``; the default freezes it after the warm-up);
- ``busy``: DK with ``--busy-poll``; ``pinned``: DK with ``--busy-poll --cpu 1`` and the client
  pinned to CPU 0 (the two processes never share a core);
- real time (``--rt-priority``, default 80): ``fifo``: DK with ``--realtime`` and the client with
  ``--realtime`` at the same priority (both with the memory locked); ``rt``: the same, server on
  CPU 1 and client on CPU 0; ``rtbusy``: ``rt`` with ``--busy-poll``.

Every scheduling has its echo, run the same way (the same CPUs and priority, the echo spinning
where serve does): ``echo`` (the default scheduling, as ``dk``), ``echo_normal`` (both under the
normal scheduler, as ``nort``), ``echo_busy``, ``echo_pinned``, ``echo_fifo``, ``echo_rt``,
``echo_rtbusy``, so that each DK run is read beside the transport's floor under the same
scheduling. Unless a run says otherwise the client runs with its defaults (SCHED_FIFO where
permitted).

``arrive`` and ``comp`` run at two control instants: the encoders' time t and t + 10 ms. Same-run
baseline: the round trip of a bare UDP echo server in Python (the transport's floor). Figures:
round trip p50 / p99 / max (client clock), the server's solve time, lost replies (never came),
replies later than 1 ms, the server's counters, and the pose error against the truth at the
control instant.

    python experiments/bench_serve.py [--duration 60] [--errors table3_gaussian] [--runs echo,dk,arrive,comp,window]
    python experiments/bench_serve.py --duration 60 --runs echo,dk,nohold,delay,gcon,busy,pinned
    python experiments/bench_serve.py --duration 60 --runs echo,window
    python experiments/bench_serve.py --duration 60 --runs echo,dk,echo_rt,rt     # as root: the real-time pair
    python experiments/bench_serve.py --duration 60 --runs echo,dk,nort --baseline-rev main --pairs 2   # paired
    python experiments/bench_serve.py --duration 60 --runs echo,dk,echo_normal,dk_normal,nort,window  # the clients

What the machine did meanwhile (sampled every 5 ms in this process, :class:`Sampler`): ``steal_ms`` /
``steal_pct`` the hypervisor's steal time over the replay (/proc/stat, all CPUs; in 10 ms clock ticks),
``srv_wait_ms`` / ``cli_wait_ms`` the time server and client waited runnable for a CPU (/proc/PID/schedstat:
other processes took it), ``runnable_max`` / ``runnable_mean`` the runnable tasks (procs_running, the sampler
included); and for the round trips over 2 ms, how many had steal in their sampling window
(``over_2ms_with_steal`` / ``over_2ms_without_steal``), how many had server or client waiting over 0.5 ms
runnable in it (``over_2ms_runqueue_wait``), and neither (``over_2ms_neither``); beside them the share of all
sampling windows with steal (``intervals_with_steal_pct``: what chance alone would give). Page faults
(/proc/PID/stat, minor + major): ``srv_faults`` / ``cli_faults`` over the replay, the round trips over 2 ms
with a fault of server or client in their window (``over_2ms_page_fault``) beside the share of all windows
with one (``intervals_with_fault_pct``).

``--baseline-rev REV`` runs every selected run also with the package of git revision REV (server,
client and echo alike), interleaved base / now ``--pairs`` times, rows named ``base:RUN``.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import markdown_table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def simulate(path: Path, duration: float, errors: str, seed: int) -> None:
    subprocess.run([PY, "-m", "cablepose", "simulate", "--trajectory", "swing", "--rate", "1000", "--ahrs-rate", "100",
                    "--ahrs-latency-ms", "10", "--duration", str(duration), "--errors", errors, "--seed", str(seed),
                    "--out", str(path), "--quiet"], check=True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: the echo server; prio: > 0 serve's --realtime PRIO (SCHED_FIFO, memory locked), 0 serve's default
#: (SCHED_FIFO where permitted, no lock), -1 the normal scheduler (--no-realtime)
ECHO = """
import os, socket, sys, time
port, prio, cpu, busy = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", port))
from cablepose.serve.protocol import REPLY_SIZE
pad = bytes(REPLY_SIZE)
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
if prio > 0:  # the scheduling of serve --realtime (same module)
    from cablepose.serve.realtime import apply
    for w in apply(prio)[1]:
        print("warning:", w, file=sys.stderr, flush=True)
elif prio == 0 and not busy:  # serve's default scheduling
    from cablepose.serve.realtime import apply_default
    apply_default()
print("listening", flush=True)
if busy:
    s.setblocking(False)
    last = time.perf_counter()
    while time.perf_counter() - last < 30:
        try:
            data, a = s.recvfrom(65536)
        except BlockingIOError:
            continue
        last = time.perf_counter()
        s.sendto(b"CPPO\\x01\\x00\\x00\\x0b" + data[8:16] + pad[16:], a)
else:
    s.settimeout(30)
    try:
        while True:
            data, a = s.recvfrom(65536)
            s.sendto(b"CPPO\\x01\\x00\\x00\\x0b" + data[8:16] + pad[16:], a)
    except socket.timeout:
        pass
"""

#: the client process: CPU pinning, then the example client itself, which schedules itself (prio as
#: ECHO's: the example's --realtime PRIO, its default, its --no-realtime). A baseline revision from
#: before the clients' scheduling gets the working tree's client_setup (the example is the working tree's)
CLIENT = """
import importlib.util, os, runpy, sys
prio, cpu, now_rt = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
import cablepose.serve.realtime as rt
if not hasattr(rt, "client_setup"):
    spec = importlib.util.spec_from_file_location("_realtime_now", now_rt)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rt.client_setup, rt.normal_scheduler = mod.client_setup, mod.normal_scheduler
sys.argv = sys.argv[4:] + (["--realtime", str(prio)] if prio > 0 else ["--no-realtime"] if prio < 0 else [])
runpy.run_path(sys.argv[0], run_name="__main__")
"""


class Sampler:
    """What the machine did during a run, sampled every ``period_s`` in a thread of this (idle)
    process on the clients' clock (time.perf_counter, the host's monotonic clock): the hypervisor's
    steal time (/proc/stat, each CPU's steal column, in clock ticks of 1 / SC_CLK_TCK s), the
    number of runnable tasks (/proc/stat procs_running, this sampler included) and the time the
    server and the client waited runnable for a CPU (/proc/PID/schedstat, ns: other processes'
    activity, or a higher priority, took their CPU)."""

    def __init__(self, period_s: float = 0.005):
        import threading

        self.period_s = period_s
        self.pids: list[int] = []
        self.rows: list[tuple] = []  # (t, steal ticks of each CPU..., procs_running, wait ns of each pid...)
        self.faults: list[list[int]] = []  # page faults of each pid so far, at each row's time
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self.tick_s = 1.0 / os.sysconf("SC_CLK_TCK")

    @staticmethod
    def _stat():
        steal, running = [], 0
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    steal.append(int(line.split()[8]))
                elif line.startswith("procs_running"):
                    running = int(line.split()[1])
        return steal, running

    def _waits(self):
        out = []
        for pid in self.pids:
            try:
                with open(f"/proc/{pid}/schedstat") as f:
                    out.append(int(f.read().split()[1]))
            except (OSError, IndexError, ValueError):
                out.append(-1)
        return out

    def _faults(self):
        """The page faults (minor + major) of each pid so far (/proc/PID/stat fields 10 and 12)."""
        out = []
        for pid in self.pids:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    rest = f.read().rsplit(")", 1)[1].split()
                out.append(int(rest[7]) + int(rest[9]))
            except (OSError, IndexError, ValueError):
                out.append(-1)
        return out

    def _sample(self):
        steal, running = self._stat()
        self.faults.append(self._faults())
        self.rows.append((time.perf_counter(), *steal, running, *self._waits()))

    def _loop(self):
        while not self._stop.wait(self.period_s):
            self._sample()

    def start(self, pids: list[int]):
        self.pids = list(pids)
        self._sample()
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join()
        self._sample()
        return self

    def figures(self, rep: pd.DataFrame) -> dict:
        """Steal time over the run and, for the round trips over 2 ms, what their windows held."""
        good = [k for k, r in enumerate(self.rows) if not self.pids or -1 not in (*r[-len(self.pids):], *self.faults[k])]
        a = np.array([self.rows[k] for k in good], dtype=float)
        flt = np.array([self.faults[k] for k in good], dtype=float).reshape(len(good), len(self.pids))
        if len(a) < 3:
            return {}
        ncpu = (a.shape[1] - 2 - len(self.pids))
        sent = rep["sent_at"].to_numpy() if "sent_at" in rep else None
        if sent is not None and np.isfinite(sent).any():  # the replay only (not the processes' start-up)
            t0, t1 = np.nanmin(sent), np.nanmax(sent) + 0.01
            keep = np.flatnonzero((a[:, 0] >= t0) & (a[:, 0] <= t1))
            if keep.size >= 3:
                a = a[max(keep[0] - 1, 0): keep[-1] + 2]
                flt = flt[max(keep[0] - 1, 0): keep[-1] + 2]
        T = a[:, 0]
        steal = a[:, 1:1 + ncpu].sum(axis=1)
        waits = a[:, 2 + ncpu:]
        wall = T[-1] - T[0]
        out = {"steal_ms": 1e3 * self.tick_s * (steal[-1] - steal[0]),
               "steal_pct": 100 * self.tick_s * (steal[-1] - steal[0]) / (wall * ncpu),
               "srv_wait_ms": 1e-6 * (waits[-1, 0] - waits[0, 0]) if waits.shape[1] else np.nan,
               "cli_wait_ms": 1e-6 * (waits[-1, 1] - waits[0, 1]) if waits.shape[1] > 1 else np.nan,
               "srv_faults": int(flt[-1, 0] - flt[0, 0]) if flt.shape[1] else -1,
               "cli_faults": int(flt[-1, 1] - flt[0, 1]) if flt.shape[1] > 1 else -1}
        rtt = rep["rtt_s"].to_numpy()
        if sent is None:
            return out
        # every sampling interval (T[k], T[k+1]]: steal ticks, the server's and client's waits, runnable tasks
        d_steal = np.diff(steal)
        d_wait = np.diff(waits, axis=0) if waits.shape[1] else np.zeros((len(T) - 1, 0))
        running = a[1:, 1 + ncpu]
        d_flt = np.diff(flt, axis=0) if flt.shape[1] else np.zeros((len(T) - 1, 0))
        with_steal = 0
        with_wait = 0
        with_fault = 0
        neither = 0
        slow = np.flatnonzero(np.isfinite(rtt) & (rtt > 2e-3))
        for i in slow:
            k0 = max(int(np.searchsorted(T, sent[i], side="right")) - 1, 0)
            k1 = min(int(np.searchsorted(T, sent[i] + rtt[i], side="left")), len(T) - 1)
            seg = slice(k0, max(k1, k0 + 1))
            st = d_steal[seg].sum() > 0
            wt = d_wait[seg].sum() > 0.5e6 if d_wait.shape[1] else False  # over 0.5 ms waited runnable
            with_steal += bool(st)
            with_wait += bool(wt)
            with_fault += bool(d_flt[seg].sum() > 0) if d_flt.shape[1] else False
            neither += not (st or wt)
        out.update(over_2ms_with_steal=with_steal, over_2ms_without_steal=len(slow) - with_steal,
                   over_2ms_runqueue_wait=with_wait, over_2ms_neither=neither, over_2ms_page_fault=with_fault,
                   intervals_with_fault_pct=100 * float((d_flt.sum(axis=1) > 0).mean()) if d_flt.shape[1] else np.nan,
                   intervals_with_steal_pct=100 * float((d_steal > 0).mean()),
                   runnable_max=int(running.max()), runnable_mean=float(running.mean()))
        return out


SAMPLE_S = 0.005  # the machine sampler's period (--sample-ms; 0: off)


def run(log: Path, workdir: Path, name: str, serve_args: list[str], offset_ms: float | None, echo: bool = False,
        rt: int = 0, cpus: tuple[int, int] | None = None, busy: bool = False, env: dict | None = None):
    """One run: a fresh server (the echo, or serve with ``serve_args``) and client. ``rt``: the
    client's (and the echo's) scheduling: > 0 SCHED_FIFO at rt with the memory locked (--realtime
    rt), 0 their defaults (SCHED_FIFO 80 where permitted), -1 the normal scheduler; ``cpus``: (server, client)
    CPUs to pin to; ``busy``: the echo spins on its socket (serve: --busy-poll in serve_args);
    ``env``: the processes' environment (a baseline revision's package: server, client and echo)."""
    port = free_port()
    if echo:
        srv = subprocess.Popen([PY, "-c", ECHO, str(port), str(rt), str(cpus[0] if cpus else -1), "1" if busy else "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        srv.stdout.readline()
    else:
        srv = subprocess.Popen([PY, "-m", "cablepose", "serve", "--port", str(port), "--idle-timeout", "30",
                                *serve_args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        line = srv.stderr.readline()
        while line.startswith("cablepose serve: warning"):
            print(f"{name}: {line.strip()}", file=sys.stderr, flush=True)
            line = srv.stderr.readline()
        if "listening" not in line:
            raise RuntimeError(f"{name}: server did not start: {line}{srv.stderr.read()}")
    out = workdir / f"{name}.parquet"
    cmd = [PY, "-c", CLIENT, str(rt), str(cpus[1] if cpus else -1), str(REPO / "src" / "cablepose" / "serve" /
                                                                         "realtime.py"),
           str(REPO / "examples" / "serve_client.py"),
           str(log), "--out", str(out), "--port", str(port)]
    if offset_ms is not None:
        cmd += ["--control-offset-ms", str(offset_ms)]
    cli = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    sampler = Sampler(SAMPLE_S).start([srv.pid, cli.pid]) if SAMPLE_S > 0 else None
    cli_out, cli_err = cli.communicate()
    if sampler is not None:
        sampler.stop()
    if cli.returncode:
        raise RuntimeError(f"{name}: client failed ({cli.returncode}): {cli_err}")
    for w in cli_err.splitlines():
        if w.startswith("warning") or w.startswith("serve_client: "):
            print(f"{name} client: {w}", file=sys.stderr, flush=True)
    _, err = srv.communicate(timeout=60)
    counters = err.strip().splitlines()[-1] if err.strip() else ""
    rep = pd.read_parquet(out)
    return rep, counters, sampler.figures(rep) if sampler is not None else {}


def truth_at(frame: pd.DataFrame, tq: np.ndarray) -> np.ndarray:
    t = frame["t"].to_numpy()
    cols = ["gt_x", "gt_y", "gt_z", "gt_roll", "gt_pitch", "gt_yaw"]
    return np.stack([np.interp(tq, t, np.unwrap(frame[c].to_numpy()) if k >= 3 else frame[c].to_numpy())
                     for k, c in enumerate(cols)], axis=1)


def pose_errors(rep: pd.DataFrame, truth: np.ndarray, skip_s: float = 1.0):
    from cablepose.models.rotations import rotation_angle_between, rotation_from_rpy

    X = rep[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy()
    ok = np.isfinite(X).all(axis=1) & (rep["t"].to_numpy() >= rep["t"].iloc[0] + skip_s)
    pos = 100 * np.linalg.norm(X[ok, :3] - truth[ok, :3], axis=1)
    ori = np.rad2deg(rotation_angle_between(rotation_from_rpy(X[ok, 3:]), rotation_from_rpy(truth[ok, 3:])))
    return pos.mean(), ori.mean(), int(ok.sum())


def summary(name: str, rep: pd.DataFrame, counters: str, truth: np.ndarray | None) -> dict:
    rtt = rep["rtt_s"].to_numpy()
    got = np.isfinite(rtt)
    if not got.any():
        return {"run": name, "packets": len(rep), "lost": len(rep), "counters": counters.replace("cablepose serve: ", "")}
    row = {"run": name, "packets": len(rep), "lost": int((~got).sum()),
           "rtt_p50_ms": 1e3 * np.percentile(rtt[got], 50), "rtt_p99_ms": 1e3 * np.percentile(rtt[got], 99),
           "rtt_max_ms": 1e3 * rtt[got].max(), "later_than_1ms": int((rtt[got] > 1e-3).sum())}
    sol = rep["solve_s"].to_numpy()
    if np.isfinite(sol).any():
        row.update(solve_p50_ms=1e3 * np.nanpercentile(sol, 50), solve_p99_ms=1e3 * np.nanpercentile(sol, 99),
                   solve_max_ms=1e3 * np.nanmax(sol))
        # the round trips over 2 ms: did the server compute that long (its own receipt-to-reply time), or
        # did the packet wait (in a socket, for a CPU: the round trip minus the server's time)?
        slow = got & (rtt > 2e-3)
        row.update(over_2ms=int(slow.sum()),
                   over_2ms_solve_max_ms=1e3 * float(np.nanmax(sol[slow])) if slow.any() else np.nan,
                   over_2ms_waited_min_ms=1e3 * float(np.nanmin(rtt[slow] - sol[slow])) if slow.any() else np.nan)
    if truth is not None:
        ok_status = rep["status"].isin(["itc5_residuals", "itc4_residual_norm", "itc3_gradient", "itc2_step",
                                        "smoothed"]).mean()
        p, o, n = pose_errors(rep, truth)
        row.update(pos_err_cm=p, ori_err_deg=o, rows_with_pose=n, solutions=f"{100 * ok_status:.1f}%")
    row["counters"] = counters.replace("cablepose serve: ", "")
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--errors", default="table3_gaussian")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", default=None, help="use this 1 kHz log instead of simulating one")
    p.add_argument("--runs", default="echo,dk,arrive,comp,window")
    p.add_argument("--out", default=None, help="also write the table as markdown")
    p.add_argument("--baseline-rev", default=None, help="also run each selected run with the package as committed "
                   "at this git revision (server, client and echo; e.g. main), interleaved with the working tree's: "
                   "base, now, base, now, ... (--pairs), so that both see the same load")
    p.add_argument("--pairs", type=int, default=1, help="with --baseline-rev: this many (base, now) pairs per run")
    p.add_argument("--rt-priority", type=int, default=80, help="SCHED_FIFO priority of the real-time runs (fifo, rt, "
                   "rtbusy and their echoes; default 80)")
    p.add_argument("--sample-ms", type=float, default=5.0, help="period of the machine sampler (steal "
                   "time, run-queue waits; a thread of this process reading /proc, about 0.1 ms of CPU per sample; "
                   "0: off)")
    a = p.parse_args(argv)
    globals()["SAMPLE_S"] = a.sample_ms / 1e3
    runs = a.runs.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        log = Path(a.log) if a.log else work / "swing1k.parquet"
        if not a.log:
            simulate(log, a.duration, a.errors, a.seed)
        frame = pd.read_parquet(log)
        t = frame["t"].to_numpy()
        rows = []
        P = str(a.rt_priority)
        # (name, serve options, control offset ms, echo, client/echo scheduling (run()'s rt), (server, client) CPUs,
        # echo spins)
        plan = [("echo", [], None, True, 0, None, False), ("dk", [], None, False, 0, None, False),
                ("echo_normal", [], None, True, -1, None, False),
                ("dk_normal", [], None, False, -1, None, False),
                ("nort", ["--no-realtime"], None, False, -1, None, False),
                ("nohold", ["--hold-ms", "0"], None, False, 0, None, False)]
        for off in (None, 10.0):
            tag = "" if off is None else "@t+10ms"
            plan.append((f"arrive{tag}", ["--hold-ms", "11", "--no-compensation"], off, False, 0, None, False))
            plan.append((f"comp{tag}", ["--hold-ms", "11", "--delay-ms", "attitude=10"], off, False, 0, None, False))
        plan += [("window", ["--mode", "window", "--lag", "0.2"], None, False, 0, None, False),
                 ("delay", ["--delay-ms", "attitude=10"], None, False, 0, None, False),
                 ("gcon", ["--gc", "on"], None, False, 0, None, False),
                 ("echo_busy", [], None, True, 0, None, True), ("busy", ["--busy-poll"], None, False, 0, None, False),
                 ("echo_pinned", [], None, True, 0, (1, 0), True),
                 ("pinned", ["--busy-poll", "--cpu", "1"], None, False, 0, (1, 0), False),
                 # real time: server and client (or echo and client) under SCHED_FIFO, memory locked
                 ("echo_fifo", [], None, True, a.rt_priority, None, False),
                 ("fifo", ["--realtime", P], None, False, a.rt_priority, None, False),
                 ("echo_rt", [], None, True, a.rt_priority, (1, 0), False),
                 ("rt", ["--realtime", P, "--cpu", "1"], None, False, a.rt_priority, (1, 0), False),
                 ("echo_rtbusy", [], None, True, a.rt_priority, (1, 0), True),
                 ("rtbusy", ["--realtime", P, "--cpu", "1", "--busy-poll"], None, False, a.rt_priority, (1, 0), False)]
        base_env = None
        if a.baseline_rev:
            from bench_common import revision_env

            base_env = revision_env(a.baseline_rev)
        sides = [("", None)] if base_env is None else [("base:", base_env), ("", None)] * max(1, a.pairs)
        for name, args, off, echo, rt, cpus, busy in plan:
            if name.split("@")[0] not in runs:
                continue
            for side, env in sides:
                t0 = time.perf_counter()
                # a revision from before the default SCHED_FIFO has no --no-realtime: its default is that
                side_args = [x for x in args if x != "--no-realtime"] if env is not None else args
                rep, counters, machine = run(log, work, (side + name).replace("@", "_").replace(":", "_"), side_args,
                                             off, echo, rt, cpus, busy, env)
                truth = None if echo else truth_at(frame, t + (0.0 if off is None else off / 1000.0))
                row = summary(side + name, rep, counters, truth)
                counters_text = row.pop("counters")
                row.update(machine)
                row["counters"] = counters_text
                rows.append(row)
                print(f"{side + name}: {time.perf_counter() - t0:.0f} s: {rows[-1]}", file=sys.stderr, flush=True)
    table = pd.DataFrame(rows)
    pd.set_option("display.width", 250)
    pd.set_option("display.max_columns", 30)
    pd.set_option("display.max_colwidth", 400)
    print(f"swing, {a.duration:g} s at 1 kHz, AHRS 100 Hz with 10 ms latency, errors {a.errors}, seed {a.seed}; "
          f"load average at the end {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
          + (f"; base: = revision {a.baseline_rev}" if a.baseline_rev else ""))
    print(table.drop(columns=["counters"]).to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for r in rows:
        print(f"{r['run']}: {r['counters']}")
    by = {r["run"]: r for r in rows}
    for tag in ("", "@t+10ms"):
        if f"arrive{tag}" in by and f"comp{tag}" in by:
            A, C = by[f"arrive{tag}"], by[f"comp{tag}"]
            print(f"compensation at the control instant {'t' if not tag else 't + 10 ms'}: position "
                  f"{A['pos_err_cm'] / C['pos_err_cm']:.2f}x, orientation {A['ori_err_deg'] / C['ori_err_deg']:.2f}x "
                  f"better than the readings as they arrive")
    if a.out:
        cells = [[f"{v:.3f}" if isinstance(v, float) else str(v) for v in row] for row in table.itertuples(index=False)]
        Path(a.out).write_text(markdown_table(list(table.columns), cells) + "\n")  # (no tabulate dependency)
    return 0


if __name__ == "__main__":
    sys.exit(main())
