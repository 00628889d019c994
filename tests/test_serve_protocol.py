"""Packets of cablepose serve: round trips, rejection of bad packets, and the server's rules on
10,000 random packets (no crash, every packet counted)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cablepose.serve.protocol import (
    FLAG_BITS,
    REPLY_SIZE,
    REQUEST_HEADER,
    STATUS_CODES,
    ProtocolError,
    Reply,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
    mask_from_bits,
    reply_to_json,
    request_from_json,
)


def test_request_round_trip_keeps_every_bit():
    rng = np.random.default_rng(1)
    v = rng.normal(size=11)
    v[[2, 9]] = np.nan
    data = encode_request(2**40 + 3, 12.345678901234567, v, t_control=12.35, flags=1)
    assert len(data) == REQUEST_HEADER + 8 * 11 == 128
    r = decode_request(data)
    assert r.seq == 2**40 + 3 and r.t == 12.345678901234567 and r.t_control == 12.35 and r.flags == 1
    np.testing.assert_array_equal(r.values, v)  # float64 exact, NaN where not valid
    # an invalid channel's value is not used even if the bytes hold a number
    w = v.copy()
    w[2] = 5.0
    r2 = decode_request(encode_request(1, 0.0, w, valid=np.isfinite(v)))
    assert math.isnan(r2.values[2]) and r2.values[1] == v[1]


def test_every_validity_mask_decodes_to_its_own_channels():
    """The decoder's cached index of invalid channels (per validity mask, at most 256 kept) gives
    each of 600 masks its own NaNs, also past the cache's size and when a mask repeats."""
    rng = np.random.default_rng(4)
    m = 12
    for k in range(600):
        valid = rng.random(m) < 0.7 if k < 500 else np.arange(m) != k % m
        v = rng.normal(size=m)
        r = decode_request(encode_request(k, 0.001 * k + 1.0, v, valid=valid))
        np.testing.assert_array_equal(np.isfinite(r.values), valid, err_msg=f"mask {k}")
        np.testing.assert_array_equal(r.values[valid], v[valid])
        assert r.values.dtype == np.float64 and r.values.flags.writeable


def test_reply_round_trip_and_symmetric_covariance():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T
    rep = Reply(seq=7, status="budget_exceeded", t_pose=1.5, horizon_s=0.011, solve_s=2e-4, iterations=3,
                flags=1 << FLAG_BITS["budget"] | 1 << FLAG_BITS["predicted"], used=0b111, dropped=0b1000,
                xyz_rpy=rng.normal(size=6), covariance=cov, n_channels=11)
    data = encode_reply(rep)
    assert len(data) == REPLY_SIZE == 272
    back = decode_reply(data)
    assert back.seq == 7 and back.status == "budget_exceeded" and back.iterations == 3
    assert back.flag_names() == ["budget", "predicted"]
    np.testing.assert_array_equal(back.covariance, cov)
    np.testing.assert_array_equal(back.xyz_rpy, rep.xyz_rpy)
    assert list(mask_from_bits(back.dropped, 11)) == [False] * 3 + [True] + [False] * 7
    line = json.loads(reply_to_json(rep))
    assert line["status"] == "budget_exceeded" and line["pose"]["x"] == rep.xyz_rpy[0]


@pytest.mark.parametrize("mutate, words", [
    (lambda d: d[:30], "shorter"),
    (lambda d: b"XXXX" + d[4:], "magic"),
    (lambda d: d[:4] + (2).to_bytes(2, "little") + d[6:], "version"),
    (lambda d: d + b"\0" * 8, "need"),
    (lambda d: d[:6] + (3).to_bytes(2, "little") + d[8:], "n_channels"),
    (lambda d: d[:16] + np.float64(np.inf).tobytes() + d[24:], "not finite"),
    (lambda d: d[:32] + (1 << 20).to_bytes(4, "little") + d[36:], "beyond"),
])
def test_bad_packets_are_refused_with_a_reason(mutate, words):
    good = encode_request(1, 0.5, np.ones(11))
    with pytest.raises(ProtocolError, match=words):
        decode_request(mutate(good))


def test_json_requests():
    r = request_from_json('{"seq": 3, "t": 0.25, "values": [1, 2, null, 4, 5, 6, 7, 8, 9, 10, 11], '
                          '"t_control": 0.3, "reset": true}', 11)
    assert r.seq == 3 and r.t == 0.25 and math.isnan(r.values[2]) and r.t_control == 0.3 and r.flags == 1
    for bad, words in (('{"seq": 1}', "missing"), ("[1, 2]", "object"), ("nope", "not JSON"),
                       ('{"seq": -1, "t": 0, "values": []}', "seq"),
                       ('{"seq": 1, "t": "x", "values": []}', "t:"),
                       ('{"seq": 1, "t": 0, "values": [1]}', "values"),
                       ('{"seq": 1, "t": 0, "values": [1,2,3,4,5,6,7,8,9,10,"a"]}', r"values\[10\]")):
        with pytest.raises(ProtocolError, match=words):
            request_from_json(bad, 11)


def test_status_codes_cover_every_estimator_status():
    from cablepose.solvers.termination import Status

    assert {s.value for s in Status} <= set(STATUS_CODES)
    assert len(set(STATUS_CODES.values())) == len(STATUS_CODES)


def _server(robot):
    from cablepose.serve.estimator import ServeSettings, StreamEstimator
    from cablepose.serve.server import Server
    from cablepose.solvers.termination import set_b

    return Server(StreamEstimator(robot, ServeSettings(termination=set_b(robot, 3.0), budget_s=10.0)))


def test_ten_thousand_random_packets_no_crash_all_counted(robot):
    """Random bytes, truncated and corrupted packets, and well-formed packets with random seq,
    t and values (inf, NaN, huge, duplicates, out of order): every one is counted and the
    server keeps answering."""
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy

    server = _server(robot)
    rng = np.random.default_rng(22)
    X = np.array([0.1, -0.1, 0.6, 0.02, -0.03, 0.1])
    z0 = predict(robot, rotation_from_rpy(X[3:][None]), X[:3][None], jacobians=False).h[0]
    answered = malformed_sent = 0
    seq, t = 0, 0.0
    kinds = rng.integers(0, 6, size=10_000)
    for k in kinds:
        if k == 0:  # random bytes of a random length
            data = rng.bytes(int(rng.integers(0, 400)))
            malformed_sent += 1
        elif k == 1:  # a good packet cut or extended
            good = encode_request(seq + 1, t + 0.001, z0)
            cut = int(rng.integers(0, len(good) * 2))
            data = good[:cut] if cut < len(good) else good + rng.bytes(cut - len(good) + 1)
            malformed_sent += 1
        elif k == 2:  # random garbage in a well-formed frame: any values, any seq and t
            v = rng.choice([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, 1.0]) * np.ones(11)
            v = np.where(rng.random(11) < 0.5, v, z0 + rng.normal(scale=rng.choice([1e-3, 1.0, 1e3]), size=11))
            data = encode_request(int(rng.integers(0, 2**63)), float(rng.normal(scale=1e6)), v)
        elif k == 3:  # a duplicate of the last good packet
            data = encode_request(max(seq, 0), t, z0)
        else:  # the stream goes on, noisy readings
            seq += 1
            t += 0.001
            data = encode_request(seq, t, z0 + rng.normal(scale=1e-3, size=11))
        out = server.handle_packet(data, __import__("time").perf_counter())
        if out is not None:
            answered += 1
            r = decode_reply(out)
            assert r.status in STATUS_CODES
    c = server.counters
    assert c.received == 10_000
    assert c.received == c.answered + c.dropped
    assert c.answered == answered
    assert c.malformed >= malformed_sent  # a random packet is, at best, rarely well formed
    assert c.internal_error == 0
    assert c.duplicate > 0 and c.out_of_order > 0
    # after all that, a good packet of the stream still gets a solved pose
    r = decode_reply(server.handle_packet(encode_request(2**63 + 5, 1e9, z0), __import__("time").perf_counter()))
    assert r.status in ("itc5_residuals", "itc2_step", "itc3_gradient", "poorly_determined")
    np.testing.assert_allclose(r.xyz_rpy, X, atol=0.01)  # set B stops once every residual is inside 3 sigma


def test_c_header_status_and_flag_numbers_match_the_protocol():
    """include/cablepose_serve.h spells the same numbers as protocol.py (a C client reads them)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "include" / "cablepose_serve.h").read_text()
    for name, code in STATUS_CODES.items():
        assert re.search(rf"CPS_STATUS_{name.upper()} = {code}\b", text), name
    for name, bit in FLAG_BITS.items():
        assert re.search(rf"CPS_FLAG_{name.upper()} = 1u << {bit}\b", text), name
    assert f"CPS_REPLY_SIZE {REPLY_SIZE}" in text and f"CPS_REQUEST_HEADER_SIZE {REQUEST_HEADER}" in text


def test_superseded_packets_are_answered_without_a_solve(robot):
    from cablepose.models.measurements import predict
    from cablepose.models.rotations import rotation_from_rpy

    server = _server(robot)
    X = np.array([0.1, -0.1, 0.6, 0.02, -0.03, 0.1])
    z = predict(robot, rotation_from_rpy(X[3:][None]), X[:3][None], jacobians=False).h[0]
    r1 = decode_reply(server.handle_packet(encode_request(1, 0.001, z), 0.0, superseded=True))
    r2 = decode_reply(server.handle_packet(encode_request(2, 0.002, z), 0.0))
    assert r1.status == "superseded" and np.isnan(r1.xyz_rpy).all()
    assert r2.status != "superseded" and np.isfinite(r2.xyz_rpy).all()
    assert server.counters.superseded == 1 and server.counters.estimated == 1
