"""Example client of ``cablepose serve``: send a log at its own rate over UDP, record the replies.

    cablepose serve --port 5710 &
    python examples/serve_client.py LOG.parquet --out replies.csv [--port 5710] [--rate 1000] [--no-realtime]

Each row of the log becomes one measurement packet (channels l1..ln, sigma1..sigman, roll,
pitch, yaw in SI; an empty cell is a missing reading), sent on the log's own clock (or at
``--rate`` Hz). The client waits for each reply until the next row is due; a reply that has not
come by then is counted lost. The replies are written with the round-trip time measured here.

Scheduling, as a 1 kHz controller on Linux runs (and with serve's own options): SCHED_FIFO 80 by
default where the system permits it (root, CAP_SYS_NICE or an rtprio limit), else a one-line
notice and the normal scheduler; ``--realtime [PRIO]`` asks for it with the memory locked and
warns when refused; ``--no-realtime`` stays under the normal scheduler (docs/serve.md).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import pandas as pd

from cablepose.serve.client import DEFAULT_PORT, ServeClient
from cablepose.serve.realtime import DEFAULT_PRIORITY, client_setup, normal_scheduler
from cablepose.solvers.uncertainty import pose_std_from_covariance


def channel_columns(frame: pd.DataFrame) -> list[str]:
    n = sum(1 for c in frame.columns if c.startswith("l") and c[1:].isdigit())
    return [f"l{i + 1}" for i in range(n)] + [f"sigma{i + 1}" for i in range(n)] + ["roll", "pitch", "yaw"]


def replay(client: ServeClient, t: np.ndarray, Z: np.ndarray, rate_hz: float | None = None,
           control_offset_s: float | None = None, first_seq: int = 1) -> pd.DataFrame:
    """Send the rows of Z (N, m) at their times t (or at rate_hz) and collect the replies."""
    N = len(t)
    period = None if rate_hz is None else 1.0 / rate_hz
    rec = {k: np.full(N, np.nan) for k in ("rtt_s", "solve_s", "horizon_s", "x", "y", "z", "roll", "pitch", "yaw",
                                          "std_x", "std_y", "std_z", "std_roll", "std_pitch", "std_yaw")}
    status = np.full(N, "lost", dtype=object)
    flags = np.full(N, "", dtype=object)
    sent_at = np.full(N, np.nan)
    X = np.full((N, 6), np.nan)
    C = np.full((N, 6, 6), np.nan)
    start = time.perf_counter() + 0.01
    for i in range(N):
        due = start + (i * period if period is not None else t[i] - t[0])
        while (now := time.perf_counter()) < due:
            if due - now > 0.0005:
                time.sleep(0.0002)
        seq = first_seq + i
        tc = t[i] + control_offset_s if control_offset_s is not None else math.nan
        sent_at[i] = time.perf_counter()
        client.send(seq, float(t[i]), Z[i], t_control=tc)
        nxt = start + ((i + 1) * period if period is not None else (t[i + 1] - t[0] if i + 1 < N else t[i] - t[0] + 0.01))
        while True:
            wait = max(nxt - time.perf_counter(), 0.0)
            r = client.receive(timeout_s=max(wait, 1e-4))
            if r is None:
                break
            j = r.seq - first_seq
            if not 0 <= j < N or status[j] != "lost":
                continue
            rec["rtt_s"][j] = time.perf_counter() - sent_at[j]
            status[j] = r.status
            flags[j] = ";".join(r.flag_names())
            rec["solve_s"][j], rec["horizon_s"][j] = r.solve_s, r.horizon_s
            X[j], C[j] = r.xyz_rpy, r.covariance
            if j == i:
                break
    normal_scheduler()  # the loop is over: the tables (a compiled kernel's first call) under the normal scheduler
    for k, col in zip(("x", "y", "z", "roll", "pitch", "yaw"), X.T):
        rec[k] = col
    ok = np.isfinite(X).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
    if ok.any():  # std in pose order [x, y, z, roll, pitch, yaw] from the tangent covariance
        S = np.full((N, 6), np.nan)
        S[ok] = pose_std_from_covariance(X[ok], C[ok])
        for k, col in zip(("std_x", "std_y", "std_z", "std_roll", "std_pitch", "std_yaw"), S.T):
            rec[k] = col
    # sent_at: the send time on this host's monotonic clock (time.perf_counter), for matching the replies with
    # what the machine did meanwhile (experiments/bench_serve.py: steal time, run-queue waits)
    return pd.DataFrame({"t": t, "status": status, "flags": flags, **rec, "sent_at": sent_at})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", help="log file (.csv or .parquet) in SI units")
    p.add_argument("--out", required=True, help="replies table to write (.csv or .parquet)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=DEFAULT_PORT)
    p.add_argument("--rate", type=float, default=None, help="send at this rate in Hz (default: the log's clock)")
    p.add_argument("--rows", type=int, default=None, help="send only the first ROWS rows")
    p.add_argument("--control-offset-ms", type=float, default=None,
                   help="ask for the pose at t + this (the control instant; default: at t)")
    rt = p.add_mutually_exclusive_group()
    rt.add_argument("--realtime", type=int, nargs="?", const=DEFAULT_PRIORITY, default=None, metavar="PRIO",
                    help=f"run under SCHED_FIFO at PRIO (1-99; without a value {DEFAULT_PRIORITY}) with the memory "
                         f"locked, a warning when refused (default: SCHED_FIFO {DEFAULT_PRIORITY} without the memory "
                         "lock where permitted, else a one-line notice and the normal scheduler)")
    rt.add_argument("--no-realtime", action="store_true", help="stay under the normal scheduler (no SCHED_FIFO attempt)")
    a = p.parse_args(argv)
    frame = pd.read_parquet(a.log) if a.log.endswith(".parquet") else pd.read_csv(a.log)
    if a.rows:
        frame = frame.iloc[: a.rows]
    Z = frame[channel_columns(frame)].to_numpy(dtype=float)
    t = frame["t"].to_numpy(dtype=float)
    sched = client_setup(a.realtime, a.no_realtime, who="serve_client")  # after the reading: the replay only
    with ServeClient(a.host, a.port) as c:
        out = replay(c, t, Z, a.rate, None if a.control_offset_ms is None else a.control_offset_ms / 1000.0)
    (out.to_parquet if a.out.endswith(".parquet") else lambda f: out.to_csv(f, index=False))(a.out)
    rtt = out["rtt_s"].to_numpy()
    got = np.isfinite(rtt)
    print(f"{len(out)} packets, {int((~got).sum())} lost; round trip p50 {1e3 * np.nanpercentile(rtt, 50):.3f} ms, "
          f"p99 {1e3 * np.nanpercentile(rtt, 99):.3f} ms, max {1e3 * np.nanmax(rtt):.3f} ms ({sched})" if got.any()
          else f"{len(out)} packets, all lost ({sched})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
