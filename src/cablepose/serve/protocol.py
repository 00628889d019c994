"""The packets of ``cablepose serve`` (docs/serve.md is the user's description; include/cablepose_serve.h the C one).

All fields are little-endian, without padding. A *measurement* packet (client to server):

====== ===== ========================================================================
offset type  field
====== ===== ========================================================================
0      4s    magic ``b"CPMS"``
4      u16   version (:data:`VERSION`)
6      u16   n_channels m (the robot's 2n + 3: l1..ln, sigma1..sigman, roll, pitch, yaw)
8      u64   seq: the client's sequence number (strictly increasing)
16     f64   t: sample time of the readings, s (the client's clock)
24     f64   t_control: the instant to predict the pose to, s (NaN: t)
32     u32   valid: bit j set = channel j holds a reading in this packet
36     u32   request flags (:data:`REQ_RESET`: restart the estimator from its initial guess)
40     f64*m values in channel order, SI (m, rad); ignored where the valid bit is clear
====== ===== ========================================================================

A *pose* packet (server to client), :data:`REPLY_SIZE` bytes:

====== ====== =======================================================================
0      4s     magic ``b"CPPO"``
4      u16    version
6      u8     status code (:data:`STATUS_CODES`)
7      u8     n_channels m
8      u64    seq of the measurement packet it answers
16     f64    t_pose: the instant the pose is for, s (t_control, or t)
24     f64    horizon, s: t_pose minus the time the solved readings describe
32     f64    solve time, s (server clock, receipt to reply)
40     u16    iterations
42     u16    reserved (0)
44     u32    flags (:data:`FLAG_BITS`)
48     u32    used: bit j = channel j entered the solve
52     u32    dropped: bit j = channel j was read but not used (fault detection or gate)
56     f64*6  pose x, y, z (m), roll, pitch, yaw (rad), R = Rz(yaw) Ry(pitch) Rx(roll); NaN if none
104    f64*21 covariance of the pose in the Pose3 tangent [omega (rad), v (m)], upper triangle row by row
====== ====== =======================================================================

Everything here is plain Python (struct); nothing is imported from the estimators.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np

__all__ = [
    "VERSION", "REQUEST_MAGIC", "REPLY_MAGIC", "REQUEST_HEADER", "REPLY_SIZE", "MAX_CHANNELS",
    "STATUS_CODES", "STATUS_NAMES", "FLAG_BITS", "REQ_RESET", "Request", "Reply", "ProtocolError",
    "encode_request", "decode_request", "encode_reply", "decode_reply", "request_size",
    "request_from_json", "reply_to_json", "mask_from_bits", "bits_from_mask", "make_reply", "with_flags",
    "with_payload", "PAYLOAD_FROM_OUT",
]

VERSION = 1
REQUEST_MAGIC = b"CPMS"
REPLY_MAGIC = b"CPPO"
MAX_CHANNELS = 32
REQ_RESET = 1

_REQ_HEAD = struct.Struct("<4sHHQddII")
_REPLY = struct.Struct("<4sHBBQdddHHIII6d21d")
REQUEST_HEADER = _REQ_HEAD.size  # 40
REPLY_SIZE = _REPLY.size  # 272

#: status code (u8) of a reply. 0-17: the estimators' statuses (cablepose.solvers.termination.Status);
#: 32 and up: the server's own.
STATUS_CODES = {
    "itc5_residuals": 0, "itc4_residual_norm": 1, "itc3_gradient": 2, "itc2_step": 3, "itc1_max_iterations": 4,
    "too_few_measurements": 5, "rank_deficient": 6, "invalid_geometry": 7, "nonfinite_measurement": 8,
    "diverged": 9, "solver_error": 10, "implausible": 11, "poorly_determined": 12, "smoothed": 13,
    "prior_only": 14, "bridged": 15, "rejected": 16,
    "budget_exceeded": 32,  # the time budget ran out before the solve stopped: the pose is its best iterate
    "out_of_order": 33,  # seq or t not after the last processed packet's: not used, no pose
    "internal_error": 34,  # the estimator raised on this packet (a bug): no pose, the server goes on
    "superseded": 35,  # a newer packet was already waiting when this one was read: not estimated, no pose
}
STATUS_NAMES = {v: k for k, v in STATUS_CODES.items()}

#: reply flag bits
FLAG_BITS = {
    "reseeded": 0,  # solved from a guess independent of the previous sample (plausibility)
    "dropped": 1,  # the per-sample fault gate dropped a channel (see the dropped mask)
    "fault": 2,  # a reading was masked by the range rule
    "suspect": 3,  # a channel beyond the gate was kept because the pose needs it
    "no_redundancy": 4,  # exactly 6 residuals: nothing checks this pose
    "budget": 5,  # the time budget cut work short (iterations capped, gate or re-seed skipped)
    "compensated": 6,  # a reading was moved in time by the motion model (declared latency or held reading)
    "predicted": 7,  # the pose was predicted forward (horizon > 0)
    "held": 8,  # a reading from an earlier packet was used (--hold-s)
    "late": 9,  # the packet arrived later than --late-s after the earliest transit seen
    "duplicate": 10,  # a repeated packet: this is the reply already sent for its seq
    "std_inflated": 11,  # the std includes the stream's variance factors (> 1)
    "implausible": 12,  # the solution was physically implausible
    "warming_up": 13,  # fewer than 30 redundant rows so far: variance factors not estimated yet
    "window": 14,  # the pose comes from the fixed-lag window smoother
}


class ProtocolError(ValueError):
    """A packet that cannot be decoded (counted as malformed by the server, never raised out of it)."""


def request_size(n_channels: int) -> int:
    return REQUEST_HEADER + 8 * int(n_channels)


@dataclass(frozen=True, eq=False)
class Request:
    seq: int
    t: float
    values: np.ndarray  # (m,) SI, NaN where not valid
    t_control: float = math.nan
    flags: int = 0

    @property
    def n_channels(self) -> int:
        return int(self.values.size)


@dataclass(frozen=True, eq=False)
class Reply:
    seq: int
    status: str
    t_pose: float
    horizon_s: float
    solve_s: float
    iterations: int
    flags: int
    used: int
    dropped: int
    xyz_rpy: np.ndarray  # (6,)
    covariance: np.ndarray  # (6, 6) tangent [omega, v]
    n_channels: int

    def flag_names(self) -> list[str]:
        return [k for k, b in FLAG_BITS.items() if self.flags >> b & 1]

    @property
    def std(self) -> np.ndarray:
        """Tangent std [omega (rad), v (m)] (sqrt of the covariance diagonal)."""
        return np.sqrt(np.diagonal(self.covariance))


def make_reply(seq, status, t_pose, horizon_s, solve_s, iterations, flags, used, dropped, xyz_rpy, covariance,
               n_channels) -> Reply:
    """A :class:`Reply` without the frozen dataclass's per-field ``object.__setattr__`` (the same
    object, a few microseconds less per packet); the caller passes the right types."""
    r = object.__new__(Reply)
    r.__dict__.update(seq=seq, status=status, t_pose=t_pose, horizon_s=horizon_s, solve_s=solve_s,
                      iterations=iterations, flags=flags, used=used, dropped=dropped, xyz_rpy=xyz_rpy,
                      covariance=covariance, n_channels=n_channels)
    return r


def _make_request(seq, t, values, t_control, flags) -> Request:
    r = object.__new__(Request)
    r.__dict__.update(seq=seq, t=t, values=values, t_control=t_control, flags=flags)
    return r


_POW2 = 1 << np.arange(MAX_CHANNELS, dtype=np.int64)
_CHANNEL = np.arange(MAX_CHANNELS, dtype=np.int64)
_UPPER = np.flatnonzero(np.triu(np.ones((6, 6), dtype=bool)))  # flat indices of the upper triangle, row by row
_LOWER_FROM_UPPER = np.empty(36, dtype=np.int64)  # full matrix (flat) from the 21 upper entries
for _k, _f in enumerate(_UPPER):
    _i, _j = divmod(int(_f), 6)
    _LOWER_FROM_UPPER[6 * _i + _j] = _LOWER_FROM_UPPER[6 * _j + _i] = _k
_NAN_CHANNELS = np.full(MAX_CHANNELS, np.nan)


def bits_from_mask(mask) -> int:
    mk = np.asarray(mask, dtype=bool)
    return int(_POW2[: mk.size] @ mk)


def mask_from_bits(bits: int, m: int) -> np.ndarray:
    return ((int(bits) >> _CHANNEL[:m]) & 1).astype(bool)


def encode_request(seq: int, t: float, values, valid=None, t_control: float = math.nan, flags: int = 0) -> bytes:
    """A measurement packet. ``values`` (m,) SI in channel order; ``valid`` (m,) bool (default:
    the finite values); invalid values are sent as NaN."""
    v = np.asarray(values, dtype="<f8").reshape(-1)
    m = v.size
    if not 6 <= m <= MAX_CHANNELS:
        raise ProtocolError(f"n_channels: {m} not in 6..{MAX_CHANNELS}")
    ok = np.isfinite(v) if valid is None else np.asarray(valid, dtype=bool)
    v = np.where(ok, v, np.nan)
    return _REQ_HEAD.pack(REQUEST_MAGIC, VERSION, m, int(seq), float(t), float(t_control), bits_from_mask(ok),
                          int(flags)) + v.tobytes()


def decode_request(data) -> Request:
    """Parse a measurement packet (any buffer: bytes, bytearray, memoryview); ProtocolError (one
    line, says what is wrong) when it is not one."""
    if len(data) < REQUEST_HEADER:
        raise ProtocolError(f"packet of {len(data)} bytes, shorter than the {REQUEST_HEADER}-byte header")
    magic, version, m, seq, t, t_control, valid, flags = _REQ_HEAD.unpack_from(data)
    if magic != REQUEST_MAGIC:
        raise ProtocolError(f"magic {magic!r}, expected {REQUEST_MAGIC!r}")
    if version != VERSION:
        raise ProtocolError(f"version {version}, this server speaks {VERSION}")
    if not 6 <= m <= MAX_CHANNELS:
        raise ProtocolError(f"n_channels {m} not in 6..{MAX_CHANNELS}")
    if len(data) != request_size(m):
        raise ProtocolError(f"packet of {len(data)} bytes, {m} channels need {request_size(m)}")
    if not math.isfinite(t):
        raise ProtocolError(f"seq {seq}: t is not finite")
    if valid >> m:
        raise ProtocolError(f"seq {seq}: validity bits set beyond channel {m}")
    # out of the buffer (bytes, bytearray or a memoryview of the server's receive buffer); measured faster than
    # np.frombuffer(...).copy() for 11 values (2.1 against 2.6 us)
    vals = np.array(_values_struct(m).unpack_from(data, REQUEST_HEADER))
    if valid != (1 << m) - 1:
        vals[_invalid_channels(valid, m)] = np.nan
    return _make_request(seq, t, vals, t_control, flags)


_VALUES: dict = {}
_INVALID: dict = {}


def _values_struct(m: int) -> struct.Struct:
    s = _VALUES.get(m)
    if s is None:
        s = _VALUES[m] = struct.Struct(f"<{m}d")
    return s


def _invalid_channels(valid: int, m: int) -> np.ndarray:
    """The channels whose valid bit is clear (a stream's few masks are remembered, at most 256)."""
    key = (valid, m)
    idx = _INVALID.get(key)
    if idx is None:
        idx = np.flatnonzero(((valid >> _CHANNEL[:m]) & 1) == 0)
        if len(_INVALID) < 256:
            _INVALID[key] = idx
    return idx


def _upper(cov: np.ndarray) -> np.ndarray:
    return np.asarray(cov, dtype=float).reshape(36)[_UPPER]


def _full(upper) -> np.ndarray:
    return np.asarray(upper, dtype=float)[_LOWER_FROM_UPPER].reshape(6, 6)


#: the reply's 27 payload numbers (pose, covariance's upper triangle) in a vector that holds the pose at 0..5
#: and the 6x6 covariance (row by row) at 18..53: the serve kernel's output (solvers.serve_kernel.OUT_F)
PAYLOAD_FROM_OUT = np.r_[np.arange(6), 18 + _UPPER]


def with_payload(r: Reply, payload: list) -> Reply:
    """``r`` carrying its 27 payload numbers (``payload``: the pose, then the covariance's upper
    triangle, as :func:`encode_reply` writes them), so that the encoder does not gather them again."""
    r.__dict__["_payload"] = payload
    return r


def with_flags(r: Reply, flags: int) -> Reply:
    """A copy of ``r`` with other flags (its payload kept)."""
    out = object.__new__(Reply)
    out.__dict__.update(r.__dict__)
    out.__dict__["flags"] = flags
    return out


def encode_reply(r: Reply) -> bytes:
    payload = r.__dict__.get("_payload")
    if payload is None:
        payload = np.asarray(r.xyz_rpy, dtype=float).reshape(6).tolist() + _upper(r.covariance).tolist()
    return _REPLY.pack(REPLY_MAGIC, VERSION, STATUS_CODES[r.status], int(r.n_channels), int(r.seq), float(r.t_pose),
                       float(r.horizon_s), float(r.solve_s), min(int(r.iterations), 65535), 0, int(r.flags),
                       int(r.used), int(r.dropped), *payload)


def decode_reply(data: bytes) -> Reply:
    if len(data) != REPLY_SIZE:
        raise ProtocolError(f"reply of {len(data)} bytes, expected {REPLY_SIZE}")
    f = _REPLY.unpack(data)
    if f[0] != REPLY_MAGIC:
        raise ProtocolError(f"magic {f[0]!r}, expected {REPLY_MAGIC!r}")
    if f[1] != VERSION:
        raise ProtocolError(f"version {f[1]}, this client speaks {VERSION}")
    return Reply(seq=f[4], status=STATUS_NAMES.get(f[2], f"code_{f[2]}"), t_pose=f[5], horizon_s=f[6], solve_s=f[7],
                 iterations=f[8], flags=f[10], used=f[11], dropped=f[12], xyz_rpy=np.array(f[13:19]),
                 covariance=_full(f[19:40]), n_channels=f[3])


# ----------------------------------------------------------------------------- JSON lines
def request_from_json(line: str, m: int) -> Request:
    """One JSON line ``{"seq": 1, "t": 0.001, "values": [... m numbers or null ...], "t_control": 0.002}``
    (``t_control`` and ``reset`` optional; null or a missing value = no reading)."""
    try:
        obj = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ProtocolError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("expected a JSON object")
    try:
        seq = obj["seq"]
        t = obj["t"]
        vals = obj["values"]
    except KeyError as exc:
        raise ProtocolError(f"missing key {exc.args[0]!r}") from None
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError(f"seq: expected an integer >= 0, got {seq!r}")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise ProtocolError(f"seq {seq}: t: expected a finite number, got {t!r}")
    if not isinstance(vals, list) or len(vals) != m:
        raise ProtocolError(f"seq {seq}: values: expected a list of {m} numbers or nulls")
    out = np.full(m, np.nan)
    for j, v in enumerate(vals):
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProtocolError(f"seq {seq}: values[{j}]: expected a number or null, got {v!r}")
        out[j] = float(v)
    tc = obj.get("t_control")
    if tc is None:
        tc = math.nan
    elif isinstance(tc, bool) or not isinstance(tc, (int, float)) or not math.isfinite(tc):
        raise ProtocolError(f"seq {seq}: t_control: expected a finite number or null, got {tc!r}")
    return Request(int(seq), float(t), out, float(tc), REQ_RESET if obj.get("reset") is True else 0)


def _num(x: float):
    return float(x) if math.isfinite(x) else None


def reply_to_json(r: Reply) -> str:
    """The reply as one JSON line (NaN as null; covariance as 6 lists of 6)."""
    return json.dumps({
        "seq": r.seq, "status": r.status, "t_pose": _num(r.t_pose), "horizon_s": _num(r.horizon_s),
        "solve_s": _num(r.solve_s), "iterations": r.iterations, "flags": r.flag_names(),
        "used": r.used, "dropped": r.dropped,
        "pose": dict(zip(("x", "y", "z", "roll", "pitch", "yaw"), map(_num, r.xyz_rpy))),
        "covariance": [[_num(v) for v in row] for row in np.asarray(r.covariance)],
    }, allow_nan=False)
