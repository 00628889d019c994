"""A Python client of ``cablepose serve`` over UDP (the packets of :mod:`cablepose.serve.protocol`).

    with ServeClient(port=5710) as c:
        reply = c.request(seq, t, values)          # send one packet, wait for its reply
        print(reply.status, reply.xyz_rpy, reply.std)

:meth:`ServeClient.send` and :meth:`ServeClient.receive` split the two for a loop that must not
block (a controller sends at its own rate and takes whatever replies have arrived).

The class leaves the process's scheduling alone; a 1 kHz controller takes the real-time scheduler
as the shipped examples do, with one call before its loop:
:func:`cablepose.serve.realtime.client_setup` (SCHED_FIFO 80 where permitted, else a one-line
notice; docs/serve.md, "The clients' scheduling").
"""

from __future__ import annotations

import math
import socket

from cablepose.serve.protocol import REPLY_SIZE, ProtocolError, Reply, decode_reply, encode_request

__all__ = ["ServeClient", "DEFAULT_PORT"]

DEFAULT_PORT = 5710


class ServeClient:
    """UDP client (loopback by default). ``timeout_s``: how long :meth:`request` waits."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, timeout_s: float = 0.1):
        self.address = (host, int(port))
        self.timeout_s = float(timeout_s)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(self.address)
        self.sock.settimeout(self.timeout_s)
        self.bad_replies = 0

    def send(self, seq: int, t: float, values, valid=None, t_control: float = math.nan, flags: int = 0) -> None:
        self.sock.send(encode_request(seq, t, values, valid, t_control, flags))

    def receive(self, timeout_s: float | None = None) -> Reply | None:
        """The next reply, or None when none arrives within the timeout (0: do not wait)."""
        self.sock.settimeout(self.timeout_s if timeout_s is None else timeout_s)
        try:
            data = self.sock.recv(REPLY_SIZE + 64)
        except (TimeoutError, BlockingIOError, socket.timeout):
            return None
        except ConnectionRefusedError:  # nobody listening (ICMP): same as no reply
            return None
        try:
            return decode_reply(data)
        except ProtocolError:
            self.bad_replies += 1
            return None

    def request(self, seq: int, t: float, values, valid=None, t_control: float = math.nan,
                flags: int = 0) -> Reply | None:
        """Send one packet and wait for the reply that answers it (older replies are skipped)."""
        self.send(seq, t, values, valid, t_control, flags)
        while True:
            r = self.receive()
            if r is None or r.seq == seq:
                return r

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "ServeClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
