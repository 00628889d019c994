"""The serving loop of ``cablepose serve``: packets in, replies out, counters kept.

:class:`Server` holds the rules (transport-independent, :meth:`Server.handle_request`); the
transports are :func:`serve_udp` (binary packets, :mod:`cablepose.serve.protocol`) and
:func:`serve_lines` (JSON lines). Rules, in order (docs/serve.md):

1. A packet that does not decode (size, magic, version, channel count, non-finite t) is
   *malformed*: counted and dropped (UDP) or answered with an error line (JSON lines).
2. A packet whose seq equals the last answered one is a *duplicate*: the reply already sent is
   sent again (flag ``duplicate``); a seq seen earlier than that is dropped. Both are counted.
3. A packet with a seq below the last one, or a t not after the last one, is *out of order*:
   answered with status ``out_of_order`` and no pose; the estimator does not see it.
4. UDP: when several packets are waiting, only the newest is estimated; the older ones are
   *superseded*: answered at once with status ``superseded`` and no pose (a controller wants the
   newest pose, and the queue drains instead of growing). Counted.
5. A packet is *late* when its transit (receipt clock minus its t) exceeds the smallest transit
   seen so far by more than ``late_s``: it is estimated as usual and its reply flagged ``late``.
6. Every other packet is estimated and answered. A reply that leaves after the time budget is
   counted in ``over_budget`` (it should never happen: the estimator cuts its work to the budget).
   An exception inside the estimator (a bug) is answered with status ``internal_error`` and
   counted; the server goes on.
"""

from __future__ import annotations

import json
import math
import select
import signal
import socket
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from cablepose.serve.protocol import (
    FLAG_BITS,
    REQ_RESET,
    ProtocolError,
    Reply,
    decode_request,
    encode_reply,
    reply_to_json,
    request_from_json,
    with_flags,
)

__all__ = ["Counters", "Server", "serve_udp", "serve_lines", "StopFlag"]

_NAN6 = np.full(6, np.nan)
_DUPLICATE, _LATE, _BUDGET = (1 << FLAG_BITS[k] for k in ("duplicate", "late", "budget"))
_NAN66 = np.full((6, 6), np.nan)


@dataclass
class Counters:
    received: int = 0
    answered: int = 0
    dropped: int = 0  # not answered (malformed, an older duplicate): received = answered + dropped
    estimated: int = 0
    malformed: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    late: int = 0
    superseded: int = 0
    budget_exceeded: int = 0  # replies whose solve the budget stopped (status budget_exceeded)
    budget_flagged: int = 0  # replies where the budget cut some work (flag budget)
    over_budget: int = 0  # replies that left after the budget
    internal_error: int = 0
    resets: int = 0

    def line(self) -> str:
        return "cablepose serve: " + ", ".join(f"{k} {v}" for k, v in asdict(self).items())


class StopFlag:
    """Set by SIGTERM / SIGINT (installed by :meth:`install`); the loops poll it."""

    def __init__(self):
        self.stop = False
        self.signal: int | None = None

    def __call__(self, signum, frame) -> None:  # noqa: ARG002 - signal handler API
        self.stop = True
        self.signal = signum

    def install(self) -> None:
        signal.signal(signal.SIGTERM, self)
        signal.signal(signal.SIGINT, self)


class Server:
    """The packet rules (module docstring) around a :class:`~cablepose.serve.estimator.StreamEstimator`."""

    def __init__(self, estimator, *, late_s: float = 0.02, duplicates_kept: int = 64):
        self.est = estimator
        self.m = estimator.m
        self.budget_s = estimator.s.budget_s
        self.late_s = float(late_s)
        self.counters = Counters()
        self.last_seq: int | None = None
        self.last_t = -math.inf
        self.last_reply: Reply | None = None
        self.seen: deque = deque(maxlen=int(duplicates_kept))
        self.seen_set: set = set()
        self.min_transit = math.inf

    def _remember(self, seq: int) -> None:
        if len(self.seen) == self.seen.maxlen:
            self.seen_set.discard(self.seen[0])
        self.seen.append(seq)
        self.seen_set.add(seq)

    def _no_pose(self, seq: int, status: str, t: float, t_recv: float) -> Reply:
        return Reply(seq=seq, status=status, t_pose=t, horizon_s=0.0, solve_s=time.perf_counter() - t_recv,
                     iterations=0, flags=0, used=0, dropped=0, xyz_rpy=_NAN6.copy(), covariance=_NAN66.copy(),
                     n_channels=self.m)

    def handle_request(self, req, t_recv: float, superseded: bool = False) -> Reply | None:
        """The reply to a decoded request (None: dropped). ``superseded``: a newer packet is waiting."""
        c = self.counters
        if req.n_channels != self.m:
            c.malformed += 1
            return None
        if self.last_reply is not None and req.seq == self.last_reply.seq:
            c.duplicate += 1
            r = self.last_reply
            return with_flags(r, r.flags | _DUPLICATE)
        if req.seq in self.seen_set:
            c.duplicate += 1
            return None
        if (self.last_seq is not None and req.seq < self.last_seq) or not req.t > self.last_t:
            c.out_of_order += 1
            return self._no_pose(req.seq, "out_of_order", req.t, t_recv)
        if superseded:
            c.superseded += 1
            reply = self._no_pose(req.seq, "superseded", req.t, t_recv)
            self.last_seq, self.last_t, self.last_reply = req.seq, req.t, reply
            self._remember(req.seq)
            return reply
        if req.flags & REQ_RESET:
            self.est.reset()
            c.resets += 1
        transit = t_recv - req.t
        self.min_transit = min(self.min_transit, transit)
        late = transit - self.min_transit > self.late_s
        try:
            reply = self.est.step(req.t, req.values, t_control=req.t_control, t_received=t_recv, seq=req.seq)
        except Exception as exc:  # noqa: BLE001 - one bad sample never stops the server
            c.internal_error += 1
            print(f"cablepose serve: internal error on seq {req.seq}: {type(exc).__name__}: {exc}", file=sys.stderr)
            reply = self._no_pose(req.seq, "internal_error", req.t, t_recv)
        c.estimated += 1
        if late:
            c.late += 1
            reply = with_flags(reply, reply.flags | _LATE)
        if reply.status == "budget_exceeded":
            c.budget_exceeded += 1
        if reply.flags & _BUDGET:
            c.budget_flagged += 1
        self.last_seq, self.last_t, self.last_reply = req.seq, req.t, reply
        self._remember(req.seq)
        return reply

    def handle_packet(self, data: bytes, t_recv: float, superseded: bool = False) -> bytes | None:
        self.counters.received += 1
        try:
            req = decode_request(data)
        except ProtocolError:
            self.counters.malformed += 1
            self.counters.dropped += 1
            return None
        reply = self.handle_request(req, t_recv, superseded)
        if reply is None:
            self.counters.dropped += 1
            return None
        out = encode_reply(reply)
        self._sent(t_recv)
        return out

    def _sent(self, t_recv: float) -> None:
        self.counters.answered += 1
        if time.perf_counter() - t_recv > self.budget_s:
            self.counters.over_budget += 1


def _decodes(data: bytes) -> bool:
    try:
        decode_request(data)
    except ProtocolError:
        return False
    return True


def _bounded(start: float, duration_s: float | None, max_packets: int | None, counters: Counters) -> bool:
    if duration_s is not None and time.perf_counter() - start >= duration_s:
        return False
    return not (max_packets is not None and counters.received >= max_packets)


def serve_udp(server: Server, sock: socket.socket, *, stop: StopFlag | None = None, duration_s: float | None = None,
              max_packets: int | None = None, idle_timeout_s: float | None = None, poll_s: float = 0.1,
              busy_poll: bool = False) -> Counters:
    """Answer packets on a bound UDP socket until stopped (flag, duration, packet count or idle time).
    ``busy_poll``: spin on the non-blocking socket instead of sleeping in ``select`` (one core at
    100%, no wake-up latency)."""
    stop = stop or StopFlag()
    sock.setblocking(False)
    start = last = time.perf_counter()
    spins = 0
    while not stop.stop and _bounded(start, duration_s, max_packets, server.counters):
        if busy_poll:
            ready = True
        else:
            try:
                ready, _, _ = select.select([sock], [], [], poll_s)
            except InterruptedError:  # pragma: no cover - PEP 475 retries; a handler may have set stop
                continue
        if not ready:
            if idle_timeout_s is not None and time.perf_counter() - last >= idle_timeout_s:
                break
            continue
        batch = []  # everything waiting now (at most 256): the newest well-formed one is estimated
        while len(batch) < 256:
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable from a client that left: not ours to die on
                break
            batch.append((data, addr, time.perf_counter()))
        if not batch:
            if busy_poll:
                spins += 1
                if spins % 4096 == 0 and idle_timeout_s is not None and time.perf_counter() - last >= idle_timeout_s:
                    break
            continue
        last = batch[-1][2]
        newest = len(batch) - 1 if len(batch) == 1 else max((k for k, (d, _, _) in enumerate(batch) if _decodes(d)),
                                                            default=-1)
        for k, (data, addr, t_recv) in enumerate(batch):
            if max_packets is not None and server.counters.received >= max_packets:
                break
            out = server.handle_packet(data, t_recv, superseded=k < newest)
            if out is not None:
                try:
                    sock.sendto(out, addr)
                except OSError:
                    pass
    return server.counters


def serve_lines(server: Server, stdin, stdout, *, stop: StopFlag | None = None,
                max_packets: int | None = None) -> Counters:
    """JSON lines: one request per input line, one reply line per answered request, until EOF."""
    stop = stop or StopFlag()
    c = server.counters
    for line in stdin:
        if stop.stop or (max_packets is not None and c.received >= max_packets):
            break
        if not line.strip():
            continue
        c.received += 1
        t_recv = time.perf_counter()
        try:
            req = request_from_json(line, server.m)
        except ProtocolError as exc:
            c.malformed += 1
            c.dropped += 1  # answered by an error line, not by a pose
            stdout.write(json.dumps({"status": "malformed", "error": str(exc)}) + "\n")
            stdout.flush()
            continue
        reply = server.handle_request(req, t_recv)
        if reply is None:
            c.dropped += 1
            continue
        stdout.write(reply_to_json(reply) + "\n")
        stdout.flush()
        server._sent(t_recv)
    return c
