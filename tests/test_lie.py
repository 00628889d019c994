"""The one SO(3)/SE(3) log and exp (cablepose.models.lie): GTSAM's Rot3/Pose3 Logmap and Expmap
at every angle, near 0 and near pi included, and the compiled kernels' twins equal to it."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from cablepose.models.lie import NEAR_PI_RAD, SMALL_ANGLE_RAD, se3_exp, se3_log, so3_exp, so3_log

#: rotation angles (rad) around each rule's switch point, at 0 and at pi
ANGLES = [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.5 * SMALL_ANGLE_RAD, SMALL_ANGLE_RAD * (1 - 1e-9),
          SMALL_ANGLE_RAD * (1 + 1e-9), 0.1, 1.0, 2.0, 3.0, np.pi - 2 * NEAR_PI_RAD, np.pi - NEAR_PI_RAD * (1 + 1e-9),
          np.pi - NEAR_PI_RAD * (1 - 1e-9), np.pi - 1e-5, np.pi - 1e-8]


def _vectors(seed=0):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(len(ANGLES) * 4, 3))
    axes[-4:] = np.eye(3)[[0, 1, 2, 0]]  # axis-aligned too
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return np.repeat(ANGLES, 4)[:, None] * axes, rng.normal(size=(len(ANGLES) * 4, 3))


def test_check_values():
    # a quarter turn about z: Exp([0, 0, pi/2]) = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(so3_exp(np.array([0.0, 0.0, np.pi / 2])), Rz, atol=1e-15)
    np.testing.assert_allclose(so3_log(Rz), [0.0, 0.0, np.pi / 2], atol=1e-15)
    # half a turn about x: angle pi, axis x (sign free at exactly pi)
    np.testing.assert_allclose(np.abs(so3_log(np.diag([1.0, -1.0, -1.0]))), [np.pi, 0.0, 0.0], atol=1e-15)
    # a pure translation is its own log; a quarter turn about z with p = (1, 0, 0): v = V^-1 p
    np.testing.assert_allclose(se3_log(np.eye(3), np.array([0.1, -0.2, 0.3])), [0, 0, 0, 0.1, -0.2, 0.3], atol=0)
    v = se3_log(Rz, np.array([1.0, 0.0, 0.0]))[3:]
    np.testing.assert_allclose(v, [np.pi / 4, -np.pi / 4, 0.0], atol=1e-15)  # V^-1 p = (pi/4)(1, -1, 0)


def test_so3_matches_gtsam_at_every_angle():
    W, _ = _vectors()
    R = so3_exp(W)
    for w, Ri in zip(W, R):
        np.testing.assert_allclose(Ri, gtsam.Rot3.Expmap(w).matrix(), rtol=0, atol=2e-16 * 8)
    logs = so3_log(R)
    for w, Ri, li in zip(W, R, logs):
        ref = gtsam.Rot3.Logmap(gtsam.Rot3(Ri))
        if np.linalg.norm(w) > np.pi - 1e-6:  # at pi, +axis and -axis are the same rotation
            np.testing.assert_allclose(so3_exp(li), Ri, atol=1e-12)
            np.testing.assert_allclose(np.linalg.norm(li), np.linalg.norm(ref), atol=1e-9)
        else:
            np.testing.assert_allclose(li, ref, rtol=0, atol=1e-9 if np.linalg.norm(w) > 3.0 else 1e-13)
            np.testing.assert_allclose(li, w, rtol=0, atol=1e-9 if np.linalg.norm(w) > 3.0 else 1e-13)


def test_se3_matches_gtsam_and_round_trips():
    W, V = _vectors(1)
    xi = np.concatenate([W, V], axis=1)
    R, p = se3_exp(xi)
    for x, Ri, pi in zip(xi, R, p):
        T = gtsam.Pose3.Expmap(x)
        np.testing.assert_allclose(Ri, T.rotation().matrix(), atol=2e-15)
        np.testing.assert_allclose(pi, T.translation(), atol=1e-14)
    L = se3_log(R, p)
    for x, Ri, pi, li in zip(xi, R, p, L):
        if np.linalg.norm(x[:3]) > np.pi - 1e-6:
            continue  # the sign of the axis at pi: checked by the round trip below
        ref = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(Ri), pi))
        tol = 1e-7 if np.linalg.norm(x[:3]) > 3.0 else 1e-12  # V^-1 grows like 1/(pi - t) near pi
        np.testing.assert_allclose(li, ref, rtol=0, atol=tol)
    R2, p2 = se3_exp(L)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(p2, p, atol=1e-6)


def test_leading_axes_and_shapes():
    W, V = _vectors(2)
    R = so3_exp(W.reshape(-1, 4, 3))
    assert R.shape == (len(ANGLES), 4, 3, 3)
    np.testing.assert_array_equal(so3_log(R).reshape(-1, 3), so3_log(R.reshape(-1, 3, 3)))
    assert se3_log(R, V.reshape(-1, 4, 3)).shape == (len(ANGLES), 4, 6)
    assert so3_log(np.eye(3)).shape == (3,)


def test_the_compiled_twins_equal_the_numpy_maps():
    ck = pytest.importorskip("cablepose.smoothing.chain_kernels")
    if not ck.available():
        pytest.skip("numba is not importable: no compiled twins")
    W, V = _vectors(3)
    for w, v in zip(W, V):
        xi = np.concatenate([w, v])
        np.testing.assert_allclose(ck.so3_exp(w.copy()), so3_exp(w), rtol=0, atol=1e-15)
        R, p = ck.se3_exp(xi)
        R0, p0 = se3_exp(xi)
        np.testing.assert_allclose(R, R0, rtol=0, atol=1e-15)
        np.testing.assert_allclose(p, p0, rtol=0, atol=1e-14)
        np.testing.assert_allclose(ck.so3_log(R0), so3_log(R0), rtol=0, atol=1e-13)
        np.testing.assert_allclose(ck.se3_log(R0, p0), se3_log(R0, p0), rtol=0, atol=1e-9)
