"""Dynamic simulation of a UACDPR: a rigid platform on elastic cables (issue 8, item 1).

Model
-----
- The platform is a rigid body: mass m, centre of mass r_G and inertia I_G (about the centre
  of mass, in the platform frame) from the robot file; gravity g = [0, 0, -9.81] m/s^2.
- Cable i runs from the swivel pulley to the attachment point a_i. Its length l_i is eq. 3
  (the wrapped arc on the pulley plus the free segment, ``cablepose.models.kinematics``), and
  it pulls the platform at a_i along t_i = (b_i - a_i)/||b_i - a_i|| (SPEC section 6).
  Because dl_i/da_i = (a_i - b_i)/||a_i - b_i|| (the arc term cancels), the elastic force
  -k_i (l_i - l0_i) dl_i/da_i is exactly k_i (l_i - l0_i) t_i: the cable force derives from
  the potential 1/2 k_i max(0, l_i - l0_i)^2 and the undamped model conserves energy.
- Elastic cable: tension tau_i = max(0, k_i (l_i - l0_i) + c_i (ldot_i - l0dot_i)), with
  k_i = EA_i / l0_i and c_i = C_i / l0_i (the stiffness EA and the strain-rate damping C of
  the robot file's ``[dynamics]`` table); tau_i = 0 is a slack cable. l0_i is the rest
  (unstretched) length the winch pays out: constant with the winches locked, a function of
  time when they are driven.
- Linear viscous damping of the platform (air drag and pulley friction, lumped):
  F = -c_v v_G, M = -c_w omega.
- Cable mass, pulley inertia and the winch servo dynamics are neglected.
- Optionally a hand (:class:`PumpingHand`): a person pumping the swing with a small horizontal
  force at the bottom of the platform, in phase with its motion, towards scheduled amplitudes;
  the default free swing is excited so (``SWING_HAND_SCHEDULE``), as on the prototype.

State and integration
---------------------
State y (13) = [p_G (3, world position of the centre of mass), q (4, unit quaternion
w, x, y, z of world_R_platform), v_G (3, world), omega (3, body frame)]. Newton's law for
the centre of mass in the world frame, Euler's equations I omega_dot = M_G - omega x I omega
in the body frame, qdot = 1/2 q (x) [0, omega]. The quaternion is normalized wherever it is
used (rotation in the right-hand side, output) and re-normalized between integration
chunks, so its norm drift never enters the dynamics.

``scipy.integrate.solve_ivp`` integrates the model in chunks (a tqdm progress bar for long
runs); its dense output samples the motion at any rate, exactly at t - d for a stream with
latency d. The default method is LSODA (Adams, switching to BDF where the problem turns stiff)
at rtol 1e-8, atol 1e-9: the cable-stretch modes (about 12 Hz on the prototype) are stiff only
mildly, so the implicit Radau pays its Jacobians for nothing. Measured on a 5 s undamped swing
(``experiments/dynamics_integrators.py``, same run): LSODA 1e-8 2.7 s / 6,393 evaluations /
3.5e-9 m; DOP853 1e-8 3.8 s / 8,404 / 1.1e-9 m; Radau 1e-7 22 s / 26,553 / 3.7e-10 m; BDF 1e-7
9.2 s with an energy drift of 1.8e-5. Slack cables put kinks in the right-hand side that cost
extra steps.
"""

from __future__ import annotations

import bisect
import math
import time as _time
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from cablepose.models.kinematics import cable_kinematics
from cablepose.models.robot import Robot
from cablepose.models.rotations import rotation_from_rpy, rpy_from_rotation, skew
from cablepose.sim.statics import GRAVITY_MPS2, solve_statics
from cablepose.sim.trajectories import COMMANDED, robot_controlled

__all__ = [
    "CableParameters",
    "cable_parameters",
    "rest_lengths_for",
    "RestLengths",
    "DynamicsResult",
    "DynamicsError",
    "integrate",
    "initial_state",
    "state_derivative",
    "energy",
    "linearized_modes",
    "quat_from_rotation",
    "rotation_from_quat",
    "simulate_regime",
    "simulate_swing",
    "simulate_driven",
    "swing_start",
    "swing_modes",
    "swing_hand",
    "PumpingHand",
    "motion_summary",
    "SPEC_SWING_LOG",
    "SWING_PUSHES",
    "SWING_HAND_SCHEDULE",
    "REGIMES",
]

#: Defaults of the robot file's optional ``[dynamics]`` table (see ``models/robot.py``).
DEFAULT_AXIAL_STIFFNESS_N = 1.0e5
DEFAULT_AXIAL_DAMPING_N_S = 40.0
DEFAULT_LINEAR_DAMPING_N_S_PER_M = 2.0
DEFAULT_ANGULAR_DAMPING_N_M_S = 0.04

REGIMES = ("quasi_static", "driven", "swing")


class DynamicsError(RuntimeError):
    """The integration left the model's domain (invalid cable geometry) or failed."""


# ----------------------------------------------------------------------------- parameters

@dataclass(frozen=True)
class CableParameters:
    """Elastic cable and platform damping parameters (SI)."""

    axial_stiffness_n: np.ndarray  # EA_i (n,)
    axial_damping_n_s: np.ndarray  # C_i (n,)
    linear_damping_n_s_per_m: float  # c_v
    angular_damping_n_m_s: float  # c_w

    def as_dict(self) -> dict:
        return {
            "axial_stiffness_n": [float(v) for v in self.axial_stiffness_n],
            "axial_damping_n_s": [float(v) for v in self.axial_damping_n_s],
            "linear_damping_n_s_per_m": float(self.linear_damping_n_s_per_m),
            "angular_damping_n_m_s": float(self.angular_damping_n_m_s),
        }


def cable_parameters(robot: Robot, damping: bool = True, **overrides) -> CableParameters:
    """The robot file's dynamics parameters (defaults where the file has none).

    ``damping=False`` zeroes every damping term (the energy check). ``overrides`` replace
    single fields (scalars broadcast to every cable).
    """
    n = robot.n_cables

    def per_cable(name, default):
        v = overrides.get(name, getattr(robot, name, None))
        return np.broadcast_to(np.asarray(default if v is None else v, dtype=float), (n,)).copy()

    def scalar(name, default):
        v = overrides.get(name, getattr(robot, name, None))
        return float(default if v is None else v)

    unknown = set(overrides) - {"axial_stiffness_n", "axial_damping_n_s", "linear_damping_n_s_per_m",
                                "angular_damping_n_m_s"}
    if unknown:
        raise ValueError(f"unknown dynamics parameter(s) {sorted(unknown)}")
    p = CableParameters(
        per_cable("axial_stiffness_n", DEFAULT_AXIAL_STIFFNESS_N),
        per_cable("axial_damping_n_s", DEFAULT_AXIAL_DAMPING_N_S),
        scalar("linear_damping_n_s_per_m", DEFAULT_LINEAR_DAMPING_N_S_PER_M),
        scalar("angular_damping_n_m_s", DEFAULT_ANGULAR_DAMPING_N_M_S),
    )
    if np.any(p.axial_stiffness_n <= 0) or not np.all(np.isfinite(p.axial_stiffness_n)):
        raise ValueError(f"axial_stiffness_n must be finite and > 0, got {p.axial_stiffness_n}")
    for name in ("axial_damping_n_s", "linear_damping_n_s_per_m", "angular_damping_n_m_s"):
        v = np.asarray(getattr(p, name))
        if np.any(v < 0) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    if not damping:
        p = CableParameters(p.axial_stiffness_n, np.zeros(n), 0.0, 0.0)
    return p


def rest_lengths_for(lengths_m, tensions_n, axial_stiffness_n) -> np.ndarray:
    """Rest lengths l0 that give tension tau at length l: tau = EA (l - l0) / l0, so
    l0 = l EA / (EA + tau). At a pose of the rigid-cable statics with its tensions, these rest
    lengths make the same pose (at rest) an exact equilibrium of the elastic model."""
    ea = np.asarray(axial_stiffness_n, dtype=float)
    return np.asarray(lengths_m, dtype=float) * ea / (ea + np.asarray(tensions_n, dtype=float))


@dataclass(frozen=True, eq=False)
class RestLengths:
    """Rest lengths l0(t) (n,) and their rates: constant (locked winches) or a C2 cubic spline
    through commanded values (driven winches)."""

    constant_m: np.ndarray | None = None
    spline: CubicSpline | None = None
    t_range: tuple[float, float] = (-np.inf, np.inf)

    def __post_init__(self):
        if self.constant_m is not None:
            object.__setattr__(self, "_zeros", np.zeros_like(self.constant_m))
        if self.spline is not None:
            object.__setattr__(self, "_knots", [float(v) for v in self.spline.x])
            object.__setattr__(self, "_coef", np.ascontiguousarray(self.spline.c.transpose(1, 0, 2)))  # (K, 4, n)

    @classmethod
    def locked(cls, l0_m) -> "RestLengths":
        return cls(constant_m=np.asarray(l0_m, dtype=float).copy())

    @classmethod
    def driven(cls, t, l0_m) -> "RestLengths":
        t = np.asarray(t, dtype=float)
        return cls(spline=CubicSpline(t, np.asarray(l0_m, dtype=float), axis=0), t_range=(float(t[0]), float(t[-1])))

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray]:
        """l0 and dl0/dt at time t: (n,) for a scalar t, (k, n) for an array of times (held
        constant outside the commanded time range)."""
        if self.constant_m is not None:
            if isinstance(t, float) or np.ndim(t) == 0:
                return self.constant_m, self._zeros
            k = np.size(t)
            return np.broadcast_to(self.constant_m, (k, self.constant_m.size)), np.zeros((k, self.constant_m.size))
        if isinstance(t, float) or np.ndim(t) == 0:  # the integrators' path: the cubic by hand
            t = float(t)
            inside = self.t_range[0] <= t <= self.t_range[1]
            tc = min(max(t, self.t_range[0]), self.t_range[1])
            x = self._knots
            i = min(max(bisect.bisect_right(x, tc) - 1, 0), len(x) - 2)
            c = self._coef[i]  # (4, n)
            h = tc - x[i]
            value = ((c[0] * h + c[1]) * h + c[2]) * h + c[3]
            rate = (3.0 * c[0] * h + 2.0 * c[1]) * h + c[2] if inside else np.zeros_like(value)
            return value, rate
        tc = np.clip(t, self.t_range[0], self.t_range[1])
        rate = self.spline(tc, 1)
        rate = np.where(np.asarray(tc == t)[..., None] if np.ndim(t) else tc == t, rate, 0.0)
        return self.spline(tc), rate


# ----------------------------------------------------------------------------- rotations

def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) = w, x, y, z (normalized here)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion w, x, y, z (w >= 0) of a rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        w = 0.5 * math.sqrt(1 + tr)
        q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    elif k == 1:
        x = 0.5 * math.sqrt(1 + 2 * R[0, 0] - tr)
        q = [(R[2, 1] - R[1, 2]) / (4 * x), x, (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x)]
    elif k == 2:
        y = 0.5 * math.sqrt(1 + 2 * R[1, 1] - tr)
        q = [(R[0, 2] - R[2, 0]) / (4 * y), (R[0, 1] + R[1, 0]) / (4 * y), y, (R[1, 2] + R[2, 1]) / (4 * y)]
    else:
        z = 0.5 * math.sqrt(1 + 2 * R[2, 2] - tr)
        q = [(R[1, 0] - R[0, 1]) / (4 * z), (R[0, 2] + R[2, 0]) / (4 * z), (R[1, 2] + R[2, 1]) / (4 * z), z]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th**2 * (K @ K)


# ----------------------------------------------------------------------------- the hand

@dataclass(frozen=True, eq=False)
class PumpingHand:
    """A person pumping the swing, as on the prototype: a small horizontal force at a point of
    the platform (``point_m``, platform frame; default the platform origin P, its bottom), along
    that point's own horizontal velocity, so that it only adds energy (or, with a negative
    amplitude error, takes it out: the person calms the swing). The x component follows the
    amplitude of the pitch swing, the y component that of the roll swing (a roll about x moves
    the bottom of the platform along y, a pitch along x):

        F_x = F_max tanh((A_pitch*(t) - A_pitch) / A_band) tanh(v_hx / v_0)
        F_y = F_max tanh((A_roll*(t) - A_roll) / A_band) tanh(v_hy / v_0),  F_z = 0,

    with the target amplitudes A*(t) piecewise linear in time (``schedule``: rows (t s, roll
    deg, pitch deg), repeated every ``cycle_s``; a NaN target: hands off, no force) and the
    amplitude the person sees estimated from the swing's phase portrait, A = sqrt(d^2 +
    (rate / Omega)^2) (d the roll or pitch from the equilibrium, rate the body rate omega_x or
    omega_y, Omega = 2 pi f of the linearized swing mode on that axis). Each push is small
    (|F| <= sqrt(2) F_max, a few N against the platform's 127 N weight; at 6 N a full push adds
    about 11 deg of roll a cycle on the prototype) and in phase with the swing, so the amplitude
    follows a ramped target over several cycles and the swing stays on the taut branch as long
    as the geometry allows, where an instantaneous blow along the linearized mode shapes jerks
    the cables slack and snaps them taut again (the previous default swing reached 500 N so).
    ``yaw_hold_n_m``: the hand also resists twisting, a moment -M_max tanh(omega_z / scale)
    about the world z axis (the large roll swing of a symmetric platform is unstable to yaw).
    The wrench is a smooth function of time and state (the integrators see no kinks). The
    energy checks run without a hand (``hand=None``): the hand's work is the energy it adds.
    """

    schedule: np.ndarray  # (K, 3): t s, roll target deg, pitch target deg
    cycle_s: float | None
    equilibrium_rp_rad: tuple[float, float]
    mode_omega_rad_s: tuple[float, float]  # 2 pi f of the roll and pitch swing modes
    max_force_n: float = 6.0
    amplitude_band_rad: float = math.radians(3.0)
    velocity_scale_mps: float = 0.05
    point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_hold_n_m: float = 0.0  # the largest twisting moment of the hand that holds the yaw
    yaw_rate_scale_rad_s: float = 0.5

    def __post_init__(self):
        sch = np.asarray(self.schedule, dtype=float)
        if sch.ndim != 2 or sch.shape[1] != 3 or sch.shape[0] < 1 or np.any(np.diff(sch[:, 0]) <= 0):
            raise ValueError("hand schedule: expected rows (t s, roll deg, pitch deg) with increasing t")
        if not (np.isfinite(self.max_force_n) and self.max_force_n >= 0):
            raise ValueError(f"max_force_n must be finite and >= 0, got {self.max_force_n}")
        object.__setattr__(self, "schedule", sch)
        object.__setattr__(self, "_t", sch[:, 0].copy())
        object.__setattr__(self, "_targets", np.deg2rad(sch[:, 1:]))

    def targets(self, t) -> np.ndarray:
        """Target (roll, pitch) amplitudes (rad) at times t: (..., 2); NaN where hands off."""
        t = np.asarray(t, dtype=float)
        tc = t if self.cycle_s is None else np.mod(t, self.cycle_s)
        out = np.stack([np.interp(tc, self._t, self._targets[:, k]) for k in range(2)], axis=-1)
        return out

    def wrench(self, t, R: np.ndarray, Y: np.ndarray, r_G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Force (k, 3) and moment about the centre of mass (k, 3), both in the world frame, at
        times t (scalar or (k,)), rotations R (k, 3, 3) and states Y (k, 13); r_G the centre of
        mass in the platform frame."""
        k = Y.shape[0]
        target = np.broadcast_to(self.targets(t), (k, 2))
        w = Y[:, 10:13]
        lever = R @ (np.asarray(self.point_m) - r_G)  # (k, 3) world, from G to the hand
        v_h = Y[:, 7:10] + _cross(np.einsum("kij,kj->ki", R, w), lever)
        roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
        pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
        d = np.stack([roll - self.equilibrium_rp_rad[0], pitch - self.equilibrium_rp_rad[1]], axis=-1)
        rate = w[:, 0:2] / np.asarray(self.mode_omega_rad_s)
        amp = np.sqrt(d * d + rate * rate)
        err = np.where(np.isnan(target), 0.0, target - amp)
        push = self.max_force_n * np.tanh(err / self.amplitude_band_rad)  # (k, 2): roll, pitch
        F = np.zeros((k, 3))
        F[:, 0] = push[:, 1] * np.tanh(v_h[:, 0] / self.velocity_scale_mps)
        F[:, 1] = push[:, 0] * np.tanh(v_h[:, 1] / self.velocity_scale_mps)
        M = _cross(lever, F)
        if self.yaw_hold_n_m > 0:  # against the yaw rate (world z): the hand resists the twist
            wz = np.einsum("kj,kj->k", R[:, 2, :], w)
            M[:, 2] -= self.yaw_hold_n_m * np.tanh(wz / self.yaw_rate_scale_rad_s)
        return F, M

    def as_dict(self) -> dict:
        return {"schedule_s_deg": self.schedule.tolist(), "cycle_s": self.cycle_s,
                "max_force_n": float(self.max_force_n), "amplitude_band_deg": math.degrees(self.amplitude_band_rad),
                "velocity_scale_mps": float(self.velocity_scale_mps),
                "yaw_hold_n_m": float(self.yaw_hold_n_m), "yaw_rate_scale_rad_s": float(self.yaw_rate_scale_rad_s),
                "point_m": [float(v) for v in self.point_m],
                "equilibrium_roll_pitch_deg": [math.degrees(v) for v in self.equilibrium_rp_rad],
                "mode_frequencies_roll_pitch_hz": [v / (2 * math.pi) for v in self.mode_omega_rad_s]}


# ----------------------------------------------------------------------------- model

def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcasting); much cheaper than np.cross on small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


@dataclass(frozen=True, eq=False)
class _Model:
    robot: Robot
    params: CableParameters
    rest: RestLengths
    gravity: np.ndarray = field(default_factory=lambda: GRAVITY_MPS2.copy())
    hand: "PumpingHand | None" = None  # an external push (a person's hand); None: a free platform

    def __post_init__(self):
        robot = self.robot
        object.__setattr__(self, "r_G", np.asarray(robot.center_of_mass_m, dtype=float))
        object.__setattr__(self, "lever", np.asarray(robot.attachments_m) - self.r_G)  # a'_i - r_G (n, 3)
        object.__setattr__(self, "inertia", np.asarray(robot.inertia_kg_m2, dtype=float))
        object.__setattr__(self, "inertia_inv", np.linalg.inv(self.inertia))
        object.__setattr__(self, "weight", robot.mass_kg * self.gravity)


def _unpack(Y: np.ndarray):
    """Y (k, 13) -> p_G, q, v_G, omega."""
    return Y[:, 0:3], Y[:, 3:7], Y[:, 7:10], Y[:, 10:13]


def _cable_state(model: _Model, t: float, Y: np.ndarray):
    """Rotations, platform-origin positions, cable lengths, rates, tensions and directions at
    states Y (k, 13). Raises DynamicsError on invalid cable geometry."""
    robot, prm = model.robot, model.params
    pG, q, v, w = _unpack(Y)
    R = rotation_from_quat(q)
    pP = pG - R @ model.r_G
    kin = cable_kinematics(robot, R, pP, jacobians=False)
    if not kin.valid.all():
        bad = np.argwhere(~kin.valid)[0]
        tb = float(np.ravel(t)[bad[0]] if np.ndim(t) else t)
        raise DynamicsError(f"t = {tb:.6f} s: cable {bad[1] + 1} geometry invalid (attachment point inside the "
                            f"pulley circle or above the pulley); the motion left the model's domain")
    d = kin.exit_point_m - kin.attachment_m  # (k, n, 3)
    dist = np.sqrt((d * d).sum(-1))
    u = d / dist[..., None]  # t_i
    lever_w = model.lever @ R.transpose(0, 2, 1)  # R (a'_i - r_G), (k, n, 3)
    w_world = (R @ w[:, :, None])[:, None, :, 0]
    va = v[:, None, :] + _cross(w_world, lever_w)
    ldot = -(u * va).sum(-1)
    l0, l0dot = model.rest(t)
    k_el = prm.axial_stiffness_n / l0
    c_el = prm.axial_damping_n_s / l0
    stretch = kin.length_m - l0
    tau = np.maximum(0.0, k_el * stretch + c_el * (ldot - l0dot))
    return R, pP, kin, u, lever_w, ldot, stretch, k_el, tau


def _accelerations(model: _Model, t: float, Y: np.ndarray):
    """Linear (world) and angular (body) accelerations at states Y (k, 13), and the tensions."""
    robot, prm = model.robot, model.params
    v, w = Y[:, 7:10], Y[:, 10:13]
    R, pP, kin, u, lever_w, ldot, stretch, k_el, tau = _cable_state(model, t, Y)
    f_cable = tau[..., None] * u  # (k, n, 3)
    F = f_cable.sum(1) + model.weight - prm.linear_damping_n_s_per_m * v
    M_world = _cross(lever_w, f_cable).sum(1)
    if model.hand is not None:
        F_h, M_h = model.hand.wrench(t, R, Y, model.r_G)
        F = F + F_h
        M_world = M_world + M_h
    M_body = (M_world[:, None, :] @ R)[:, 0] - prm.angular_damping_n_m_s * w  # R^T M
    Iw = w @ model.inertia.T
    wdot = (M_body - _cross(w, Iw)) @ model.inertia_inv.T
    return F / robot.mass_kg, wdot, tau


def _derivative_single(model: _Model, t: float, y: np.ndarray) -> np.ndarray:
    """dy/dt for one state (13,): the same model as :func:`_accelerations`, written with
    scalar arithmetic where numpy's per-call overhead dominates (the integrators call this
    path; a test holds the two equal)."""
    robot, prm = model.robot, model.params
    qw, qx, qy, qz = y[3], y[4], y[5], y[6]
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / nq, qx / nq, qy / nq, qz / nq
    R = np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
        [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
        [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
    ])
    pP = y[0:3] - R @ model.r_G
    kin = cable_kinematics(robot, R[None], pP[None], jacobians=False)
    if not kin.valid.all():
        bad = int(np.flatnonzero(~kin.valid[0])[0])
        raise DynamicsError(f"t = {t:.6f} s: cable {bad + 1} geometry invalid (attachment point inside the "
                            f"pulley circle or above the pulley); the motion left the model's domain")
    d = kin.exit_point_m[0] - kin.attachment_m[0]  # (n, 3)
    u = d / np.sqrt((d * d).sum(1))[:, None]
    lever_w = model.lever @ R.T
    v = y[7:10]
    wx, wy, wz = y[10], y[11], y[12]
    ww = R @ y[10:13]
    # omega_world x lever: lever @ [omega]x^T
    Wx = np.array([[0.0, ww[2], -ww[1]], [-ww[2], 0.0, ww[0]], [ww[1], -ww[0], 0.0]])
    va = v + lever_w @ Wx
    ldot = -(u * va).sum(1)
    l0, l0dot = model.rest(t)
    tau = prm.axial_stiffness_n / l0 * (kin.length_m[0] - l0) + prm.axial_damping_n_s / l0 * (ldot - l0dot)
    np.maximum(tau, 0.0, out=tau)
    f = tau[:, None] * u
    F = f.sum(0) + model.weight - prm.linear_damping_n_s_per_m * v
    A = lever_w.T @ f  # sum_i lever_i f_i^T; the moment is its skew part
    Mw = np.array([A[1, 2] - A[2, 1], A[2, 0] - A[0, 2], A[0, 1] - A[1, 0]])
    if model.hand is not None:
        F_h, M_h = model.hand.wrench(t, R[None], y[None], model.r_G)
        F = F + F_h[0]
        Mw = Mw + M_h[0]
    Mb = Mw @ R
    I = model.inertia
    Iw = I @ y[10:13]
    cw = prm.angular_damping_n_m_s
    rhs = np.array([Mb[0] - cw * wx - (wy * Iw[2] - wz * Iw[1]),
                    Mb[1] - cw * wy - (wz * Iw[0] - wx * Iw[2]),
                    Mb[2] - cw * wz - (wx * Iw[1] - wy * Iw[0])])
    wdot = model.inertia_inv @ rhs
    a = F / robot.mass_kg
    out = np.empty(13)
    out[0:3] = v
    out[3] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    out[4] = 0.5 * (qw * wx + qy * wz - qz * wy)
    out[5] = 0.5 * (qw * wy - qx * wz + qz * wx)
    out[6] = 0.5 * (qw * wz + qx * wy - qy * wx)
    out[7:10] = a
    out[10:13] = wdot
    return out


def state_derivative(model: _Model, t: float, y: np.ndarray) -> np.ndarray:
    """dy/dt for y (13,) or (13, k) (the ``vectorized`` layout of solve_ivp)."""
    y = np.asarray(y, dtype=float)
    if y.ndim == 1:
        return _derivative_single(model, t, y)
    Y = y.reshape(13, -1).T
    pG, q, v, w = _unpack(Y)
    vdot, wdot, _ = _accelerations(model, t, Y)
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    qw, qx, qy, qz = qn.T
    wx, wy, wz = w.T
    qdot = 0.5 * np.stack([
        -qx * wx - qy * wy - qz * wz,
        qw * wx + qy * wz - qz * wy,
        qw * wy - qx * wz + qz * wx,
        qw * wz + qx * wy - qy * wx,
    ], axis=1)
    out = np.concatenate([v, qdot, vdot, wdot], axis=1).T
    return out.reshape(y.shape)


def energy(model: _Model, t, Y: np.ndarray) -> np.ndarray:
    """Total mechanical energy (J) at states Y (N, 13) and times t (N,): kinetic + gravity +
    elastic (only stretched cables store energy)."""
    Y = np.atleast_2d(np.asarray(Y, dtype=float))
    _, _, _, _, _, _, stretch, k_el, _ = _cable_state(model, np.asarray(t, dtype=float), Y)
    v, w = Y[:, 7:10], Y[:, 10:13]
    kin = 0.5 * model.robot.mass_kg * (v * v).sum(1) + 0.5 * ((w @ model.inertia) * w).sum(1)
    grav = -Y[:, 0:3] @ model.weight
    el = 0.5 * (k_el * np.maximum(stretch, 0.0) ** 2).sum(1)
    return kin + grav + el


def initial_state(robot: Robot, xyz_rpy, twist_body=None) -> np.ndarray:
    """State y0 (13,) of the platform at pose [x, y, z, roll, pitch, yaw] (platform origin P)
    with body twist [omega, v_P] (rad/s, m/s; body frame, GTSAM order; default at rest)."""
    X = np.asarray(xyz_rpy, dtype=float)
    R = rotation_from_rpy(X[3:])
    rG = np.asarray(robot.center_of_mass_m)
    pG = X[:3] + R @ rG
    tw = np.zeros(6) if twist_body is None else np.asarray(twist_body, dtype=float)
    w, vP_body = tw[:3], tw[3:]
    vG = R @ (vP_body + np.cross(w, rG))
    return np.concatenate([pG, quat_from_rotation(R), vG, w])


# ----------------------------------------------------------------------------- integration

@dataclass(frozen=True, eq=False)
class DynamicsResult:
    """A dynamic run sampled at ``t``; ``state_at`` evaluates the dense solution anywhere in
    [t_start, t_end] (NaN outside)."""

    t: np.ndarray  # (N,)
    xyz_rpy: np.ndarray  # (N, 6) platform origin P and attitude
    twist_body: np.ndarray  # (N, 6) [omega, v_P] in the platform frame (GTSAM Pose3 tangent order)
    tensions_n: np.ndarray  # (N, n)
    rest_lengths_m: np.ndarray  # (N, n)
    states: np.ndarray  # (N, 13)
    settings: dict  # method, tolerances, parameters, wall time, evaluations
    _segments: list = field(repr=False, default_factory=list)
    _model: _Model | None = field(repr=False, default=None)

    @property
    def slack(self) -> np.ndarray:
        """(N, n) True where a cable is slack (zero tension)."""
        return self.tensions_n <= 0.0

    def state_at(self, times) -> np.ndarray:
        """States (M, 13) at arbitrary times from the dense output (NaN outside the run)."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        out = np.full((times.size, 13), np.nan)
        for t0, t1, sol in self._segments:
            m = (times >= t0) & (times <= t1)
            if m.any():
                out[m] = sol(times[m]).T
        return out

    def pose_at(self, times) -> tuple[np.ndarray, np.ndarray]:
        """world_R_platform (M, 3, 3) and world_p_platform (M, 3) at arbitrary times (NaN outside)."""
        Y = self.state_at(times)
        R = rotation_from_quat(Y[:, 3:7])
        pP = Y[:, 0:3] - R @ np.asarray(self._model.robot.center_of_mass_m)
        return R, pP


def _outputs(model: _Model, t: np.ndarray, Y: np.ndarray):
    robot = model.robot
    R = rotation_from_quat(Y[:, 3:7])
    rG = np.asarray(robot.center_of_mass_m)
    pP = Y[:, 0:3] - R @ rG
    w = Y[:, 10:13]
    vP_world = Y[:, 7:10] - np.cross(np.einsum("kij,kj->ki", R, w), R @ rG)
    vP_body = np.einsum("kji,kj->ki", R, vP_world)
    tau = _cable_state(model, t, Y)[-1]
    l0 = np.array(np.broadcast_to(model.rest(t)[0], tau.shape))
    X = np.concatenate([pP, rpy_from_rotation(R)], axis=1)
    return X, np.concatenate([w, vP_body], axis=1), tau, l0


def _hand_summary(model: _Model, t: np.ndarray, Y: np.ndarray) -> dict:
    """The hand's force over the sampled run and its work (J, trapezoid over the samples): the
    power of its wrench is F . v_G + M_G . omega (world), split into energy put in and taken out."""
    R = rotation_from_quat(Y[:, 3:7])
    F, M = model.hand.wrench(t, R, Y, model.r_G)
    power = (F * Y[:, 7:10]).sum(1) + (M * np.einsum("kij,kj->ki", R, Y[:, 10:13])).sum(1)
    mag = np.linalg.norm(F, axis=1)
    dt = np.diff(t)
    pos, neg = np.maximum(power, 0.0), np.minimum(power, 0.0)
    return {"force_max_n": float(mag.max()), "force_mean_n": float(mag.mean()),
            "work_in_j": float((0.5 * (pos[1:] + pos[:-1]) * dt).sum()),
            "work_out_j": float(-(0.5 * (neg[1:] + neg[:-1]) * dt).sum())}


def integrate(robot: Robot, y0: np.ndarray, t_eval, rest: RestLengths, params: CableParameters | None = None, *,
              method: str = "LSODA", rtol: float = 1e-8, atol: float | None = None, chunk_s: float = 1.0,
              max_step: float = np.inf, progress: bool = False, t_start: float | None = None,
              impulses=(), hand: PumpingHand | None = None) -> DynamicsResult:
    """Integrate the platform dynamics from state y0 at ``t_start`` (default t_eval[0]) and
    sample at ``t_eval`` (any rate: dense output).

    ``impulses``: pushes, each (t_s, dv_G (3, world, m/s), domega (3, body, rad/s)): an
    instantaneous change of the velocities at t_s (a blow; the pose stays continuous).
    ``hand``: a :class:`PumpingHand` pushing the platform (None: no external force).

    ``atol`` default: 0.1 * rtol per state component (m, unit quaternion, m/s, rad/s).
    The run is split into chunks of ``chunk_s`` (progress bar with ``progress``); the
    quaternion is re-normalized at every chunk boundary.
    """
    params = cable_parameters(robot) if params is None else params
    model = _Model(robot, params, rest, hand=hand)
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.ndim != 1 or t_eval.size == 0 or np.any(np.diff(t_eval) <= 0) or not np.all(np.isfinite(t_eval)):
        raise ValueError("t_eval: expected a non-empty, finite, strictly increasing time vector")
    t0 = float(t_eval[0]) if t_start is None else float(t_start)
    t1 = float(t_eval[-1])
    if t0 > t_eval[0]:
        raise ValueError(f"t_start {t0} is after the first output time {t_eval[0]}")
    atol = 0.1 * rtol if atol is None else atol
    fun = lambda t, y: state_derivative(model, t, y)  # noqa: E731
    vectorized = method in ("Radau", "BDF")
    y = np.asarray(y0, dtype=float).copy()
    segments = []
    nfev = njev = nsteps = 0
    edges = np.arange(t0, t1, chunk_s) if t1 > t0 else np.array([t0])
    edges = np.append(edges, t1) if t1 > t0 else edges
    kicks = {}
    for tk, dv, dw in impulses:
        if t0 < tk < t1:
            kick = np.concatenate([np.asarray(dv, dtype=float), np.asarray(dw, dtype=float)])
            kicks[float(tk)] = kicks.get(float(tk), 0.0) + kick
    if kicks:
        edges = np.unique(np.concatenate([edges, list(kicks)]))
    bar = None
    if progress and edges.size > 2:
        from tqdm import tqdm

        bar = tqdm(total=round(t1 - t0, 6), desc="integrating", leave=False,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s simulated [{elapsed}<{remaining}]")
    wall = _time.perf_counter()
    try:
        for a, b in zip(edges[:-1], edges[1:]):
            y[3:7] /= np.linalg.norm(y[3:7])
            if float(a) in kicks:
                y[7:13] += kicks[float(a)]
            try:
                sol = solve_ivp(fun, (a, b), y, method=method, rtol=rtol, atol=atol, dense_output=True,
                                vectorized=vectorized, max_step=max_step)
            except DynamicsError:
                raise
            if sol.status != 0:
                raise DynamicsError(f"integration failed at t = {sol.t[-1]:.6f} s: {sol.message}")
            nfev += sol.nfev
            njev += sol.njev
            nsteps += sol.t.size - 1
            segments.append((float(a), float(b), sol.sol))
            y = sol.y[:, -1].copy()
            if bar is not None:
                bar.update(round(b - a, 6))
    finally:
        if bar is not None:
            bar.close()
    wall = _time.perf_counter() - wall
    res = DynamicsResult(t_eval, np.empty(0), np.empty(0), np.empty(0), np.empty(0), np.empty(0), {}, segments, model)
    if not segments:  # a single output time equal to the start
        Y = y[None].copy()
        segments.append((t0, t0, lambda tt: np.repeat(y[:, None], np.size(tt), axis=1)))
    else:
        Y = res.state_at(t_eval)
    Y[:, 3:7] /= np.linalg.norm(Y[:, 3:7], axis=1, keepdims=True)
    X, twist, tau, l0 = _outputs(model, t_eval, Y)
    settings = {
        "method": method, "rtol": rtol, "atol": atol, "chunk_s": chunk_s, "t_start_s": t0, "t_end_s": t1,
        "nfev": int(nfev), "njev": int(njev), "steps": int(nsteps), "wall_time_s": wall,
        "parameters": params.as_dict(), "gravity_mps2": [float(g) for g in model.gravity],
        "impulses": [[tk, *map(float, v)] for tk, v in sorted(kicks.items())],
        "hand": None if hand is None else {**hand.as_dict(), **_hand_summary(model, t_eval, Y)},
        "state": "p_G, quaternion (w, x, y, z, normalized in use), v_G (world), omega (body)",
    }
    return DynamicsResult(t_eval, X, twist, tau, l0, Y, settings, segments, model)


# ----------------------------------------------------------------------------- linearization

def linearized_modes(robot: Robot, xyz_rpy, rest: RestLengths, params: CableParameters | None = None,
                     step: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues of the dynamics linearized at a pose at rest (numerical Jacobian by central
    differences), in minimal coordinates x = [dp_G (world), dtheta (body, R = R0 Exp(dtheta)),
    v_G, omega] (12).

    Returns (eigenvalues (12,), eigenvectors (12, 12), A (12, 12)). For an undamped model at
    an equilibrium the eigenvalues are +-i omega_k; the small-swing frequencies are
    |Im lambda| / 2 pi.
    """
    params = cable_parameters(robot) if params is None else params
    model = _Model(robot, params, rest)
    y0 = initial_state(robot, xyz_rpy)
    R0 = rotation_from_quat(y0[3:7])

    def accel(x):
        y = y0.copy()
        y[0:3] = y0[0:3] + x[0:3]
        y[3:7] = quat_from_rotation(R0 @ _exp_so3(x[3:6]))
        y[7:10] = x[6:9]
        y[10:13] = x[9:12]
        vdot, wdot, _ = _accelerations(model, 0.0, y[None])
        return np.concatenate([vdot[0], wdot[0]])

    A = np.zeros((12, 12))
    A[0:3, 6:9] = np.eye(3)
    A[3:6, 9:12] = np.eye(3)  # dtheta_dot = omega to first order at rest
    for j in range(12):
        e = np.zeros(12)
        e[j] = step
        A[6:12, j] = (accel(e) - accel(-e)) / (2 * step)
    lam, vec = np.linalg.eig(A)
    return lam, vec, A


# ----------------------------------------------------------------------------- regimes

def _as_controlled(robot: Robot, commanded) -> np.ndarray:
    """Commanded x, y, z, yaw (N, 4) as the robot's controlled coordinates (any n); an array
    with another column count is taken as already in ``robot.controlled_coordinates`` order."""
    C = np.atleast_2d(np.asarray(commanded, dtype=float))
    return robot_controlled(robot, C) if C.shape[1] == len(COMMANDED) else C


def _equilibrium(robot: Robot, controlled, params: CableParameters):
    where = ", ".join(f"{v:.4g}" for v in np.ravel(np.asarray(controlled, dtype=float)))
    where = f"({where}) (x, y, z in m, yaw in rad)"
    st = solve_statics(robot, _as_controlled(robot, controlled))
    if not st.converged[0]:
        raise DynamicsError(f"statics did not converge at the start pose {where}")
    X = st.xyz_rpy[0]
    R = rotation_from_rpy(X[3:])
    lengths = cable_kinematics(robot, R, X[:3], jacobians=False).length_m[0]
    tau = st.tensions_n[0]
    if np.any(tau <= 0):
        raise DynamicsError(f"the start pose {where} is not in the static workspace: it needs a cable to push "
                            f"(statics tensions {np.round(tau, 2).tolist()} N)")
    return X, rest_lengths_for(lengths, tau, params.axial_stiffness_n), tau


def swing_start(robot: Robot, controlled=(0.0, 0.0, 0.5, 0.0), tilt_rpy_rad=(0.0, 0.0, 0.0),
                twist_body=None, params: CableParameters | None = None):
    """Locked winches: rest lengths from the statics at ``controlled`` (x, y, z, yaw), and a
    start state displaced from that equilibrium by ``tilt_rpy_rad`` (added to its roll, pitch,
    yaw; the position follows so that the centre of mass stays put) and pushed with
    ``twist_body``. Returns (y0, RestLengths, equilibrium xyz_rpy, equilibrium tensions)."""
    params = cable_parameters(robot) if params is None else params
    X, l0, tau = _equilibrium(robot, controlled, params)
    R_eq = rotation_from_rpy(X[3:])
    rG = np.asarray(robot.center_of_mass_m)
    X1 = X.copy()
    X1[3:] = X[3:] + np.asarray(tilt_rpy_rad, dtype=float)
    R1 = rotation_from_rpy(X1[3:])
    X1[:3] = X[:3] + R_eq @ rG - R1 @ rG  # same centre of mass
    return initial_state(robot, X1, twist_body), RestLengths.locked(l0), X, tau


def swing_modes(robot: Robot, xyz_rpy, rest: RestLengths, params: CableParameters | None = None):
    """The small-oscillation modes at an equilibrium: frequencies (Hz, ascending) and real
    mode shapes (k, 12) in the coordinates of :func:`linearized_modes`, each scaled so that its
    largest displacement component (of dp_G in m, dtheta in rad) is +1. On the prototype the
    three lowest are the swing modes (rotation-dominated: yaw, roll, pitch at the workspace
    centre), the others stretch the cables. Damping is ignored (the undamped model's modes)."""
    params = cable_parameters(robot) if params is None else params
    undamped = CableParameters(params.axial_stiffness_n, np.zeros_like(params.axial_damping_n_s), 0.0, 0.0)
    lam, vec, _ = linearized_modes(robot, xyz_rpy, rest, undamped)
    keep = np.flatnonzero(lam.imag > 0)
    keep = keep[np.argsort(lam.imag[keep])]
    freqs = lam.imag[keep] / (2 * np.pi)
    shapes = []
    for i in keep:
        v = vec[:, i]
        comp = v[int(np.argmax(np.abs(v[:6])))]
        shapes.append((v / comp).real)
    return freqs, np.array(shapes)


# ----------------------------------------------------------------------------- simulations

#: a mode rotates when its largest rotation component (rad) is at least this share of its
#: largest displacement component (mode shapes are scaled so that the latter is 1)
SWING_MODE_MIN_ROTATION = 0.1


def swing_mode_axes(freqs: np.ndarray, shapes: np.ndarray) -> dict[int, int]:
    """``{body axis (0 roll, 1 pitch, 2 yaw): mode index}``: for each axis the lowest mode whose
    rotation is dominated by that axis (:data:`SWING_MODE_MIN_ROTATION`). On the prototype these
    are the three lowest modes; on a stiffer robot such as the RoboCrane the lowest mode is the
    vertical bounce (no rotation) and the swing modes come above it. An axis without such a mode
    is left out."""
    out: dict[int, int] = {}
    for k in np.argsort(freqs):
        rot = np.abs(shapes[k][3:6])
        axis = int(np.argmax(rot))
        if rot[axis] >= SWING_MODE_MIN_ROTATION and axis not in out:
            out[axis] = int(k)
    return out


#: the largest linearized tension change a swing may cause, as a share of each cable's
#: equilibrium tension (:func:`taut_amplitudes_rad`)
TAUT_TENSION_SHARE = 0.5


def taut_amplitudes_rad(robot: Robot, X_eq, rest: RestLengths, params: CableParameters, freqs: np.ndarray,
                        shapes: np.ndarray, share: float = TAUT_TENSION_SHARE) -> np.ndarray:
    """(3,) per body axis (roll, pitch, yaw), the rotation amplitude (rad) of its swing mode
    (:func:`swing_mode_axes`) at which the linearized change of some cable's tension reaches
    ``share`` of its equilibrium tension (inf: no such mode, or no tension change). On a robot
    whose locked winches leave the platform free to swing (fewer than six cables, the
    prototype: 55 deg roll, 41 deg pitch) this is far above the default swing; where six or
    more taut cables hold every coordinate (RoboCrane, CoGiRo, IPAnema 1) a rotation stretches
    the cables and it is a fraction of a degree to a few degrees: a larger amplitude would go
    slack, not swing."""
    model = _Model(robot, params, rest)
    y0 = initial_state(robot, X_eq)
    R0 = rotation_from_quat(y0[3:7])
    tau0 = _cable_state(model, 0.0, y0[None])[-1][0]

    def tension(x):
        y = y0.copy()
        y[0:3] = y0[0:3] + x[0:3]
        y[3:7] = quat_from_rotation(R0 @ _exp_so3(x[3:6]))
        return _cable_state(model, 0.0, y[None])[-1][0]

    out = np.full(3, np.inf)
    eps = 1e-4
    for axis, k in swing_mode_axes(freqs, shapes).items():
        x = shapes[k][:6] / shapes[k][3 + axis]  # 1 rad about the axis
        slope = np.abs(tension(eps * x) - tension(-eps * x)) / (2 * eps)  # N per rad
        with np.errstate(divide="ignore"):
            out[axis] = float(np.min(np.where(slope > 0, share * tau0 / slope, np.inf)))
    return out


def _modal_velocity(freqs: np.ndarray, shapes: np.ndarray, amplitudes_rad) -> np.ndarray:
    """Velocity (6: v_G world, omega body) that starts the swing modes (:func:`swing_mode_axes`)
    with the given amplitudes (rad) of roll, pitch and yaw: a mode of frequency f with rotation
    amplitude a about its axis starts with velocity a 2 pi f phi (phi scaled so that its rotation
    about that axis is 1)."""
    amp = np.asarray(amplitudes_rad, dtype=float)
    if amp.shape != (3,):
        raise ValueError(f"expected three amplitudes (roll, pitch, yaw), got {amplitudes_rad!r}")
    xd = np.zeros(12)
    axes = swing_mode_axes(freqs, shapes)
    for axis in range(3):
        if amp[axis] == 0.0:
            continue
        if axis not in axes:
            raise DynamicsError(f"no swing mode rotates about the body {'xyz'[axis]} axis at this pose; cannot push "
                                f"a {('roll', 'pitch', 'yaw')[axis]} swing")
        k = axes[axis]
        phi = shapes[k]
        xd += amp[axis] * 2 * np.pi * freqs[k] * phi / phi[3 + axis]
    return xd[:6]


#: The prototype's free-swing log of SPEC section 10, in the keys of :func:`motion_summary`.
SPEC_SWING_LOG = {
    "roll_amplitude_deg": "30-40", "pitch_amplitude_deg": "30-40", "swing_frequency_hz": "1.5-2",
    "vertical_frequency_hz": 3.7, "speed_mean_mps": 0.41, "speed_p95_mps": 1.07, "speed_max_mps": 1.5,
    "angular_rate_mean_deg_s": 146.0, "angular_rate_max_deg_s": 420.0, "acceleration_mps2": "6-16",
    "tension_range_n": [2.7, 132.0], "slack": "one cable at times",
}


def _dominant_hz(t: np.ndarray, x: np.ndarray, band=(0.5, 10.0)) -> float:
    """Frequency (Hz) of the largest peak of the (Hann-windowed) spectrum of x(t) in ``band``."""
    if t.size < 16:
        return float("nan")
    dt = float(np.median(np.diff(t)))
    x = np.asarray(x, dtype=float) - np.mean(x)
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    f = np.fft.rfftfreq(x.size, dt)
    m = (f >= band[0]) & (f <= band[1])
    return float(f[m][np.argmax(spec[m])]) if m.any() else float("nan")


def motion_summary(t, xyz_rpy, twist_body, tensions_n) -> dict:
    """Statistics of a dynamic run in the terms of SPEC section 10 (``SPEC_SWING_LOG``): the
    speed of the platform origin P (m/s) and the angular rate (deg/s), mean, p95 and peak; roll,
    pitch and yaw ranges and their half peak-to-peak (the swing amplitude, deg); the dominant
    frequencies of roll, pitch and the vertical position z (the bounce; spectral peak in 0.5-10
    Hz); the acceleration of P (m/s^2, finite differences of its world velocity: p95 and peak);
    the cable tensions (range, the share of samples with a slack cable, the largest tension)."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(xyz_rpy, dtype=float)
    tw = np.asarray(twist_body, dtype=float)
    tau = np.asarray(tensions_n, dtype=float)
    speed = np.linalg.norm(tw[:, 3:], axis=1)
    rate = np.rad2deg(np.linalg.norm(tw[:, :3], axis=1))
    deg = np.rad2deg(X[:, 3:])
    R = rotation_from_rpy(X[:, 3:])
    v_world = np.einsum("kij,kj->ki", R, tw[:, 3:])
    acc = np.linalg.norm(np.gradient(v_world, t, axis=0), axis=1) if t.size > 2 else np.zeros(t.size)
    out = {
        "speed_mean_mps": float(speed.mean()), "speed_p95_mps": float(np.percentile(speed, 95)),
        "speed_max_mps": float(speed.max()),
        "angular_rate_mean_deg_s": float(rate.mean()), "angular_rate_p95_deg_s": float(np.percentile(rate, 95)),
        "angular_rate_max_deg_s": float(rate.max()),
        "acceleration_p95_mps2": float(np.percentile(acc, 95)), "acceleration_max_mps2": float(acc.max()),
    }
    for k, name in enumerate(("roll", "pitch", "yaw")):
        out[f"{name}_range_deg"] = [float(deg[:, k].min()), float(deg[:, k].max())]
        out[f"{name}_amplitude_deg"] = float(0.5 * (deg[:, k].max() - deg[:, k].min()))
    out["roll_frequency_hz"] = _dominant_hz(t, X[:, 3])
    out["pitch_frequency_hz"] = _dominant_hz(t, X[:, 4])
    out["vertical_frequency_hz"] = _dominant_hz(t, X[:, 2])
    out["tension_range_n"] = [float(tau.min()), float(tau.max())]
    out["tension_p99_n"] = float(np.percentile(tau, 99))
    out["slack_share"] = float((tau <= 0.0).any(axis=1).mean())
    return out


def _simulation(robot: Robot, res: DynamicsResult, errors, seed: int, streams, description: dict, extra: dict):
    """A :class:`cablepose.sim.simulate.Simulation` from a dynamic run (same sensor pipeline)."""
    from cablepose.sim.simulate import Simulation, robot_metadata, measure
    from cablepose.sim.statics import StaticsResult

    X, tau = res.xyz_rpy, res.tensions_n
    clean, Z, smeta = measure(robot, res.t, X, tau, errors, seed, streams,
                              pose_fn=lambda times: res.pose_at(times))
    N = res.t.size
    valid = np.isfinite(X).all(axis=1)
    st = StaticsResult(X, tau, np.full(N, np.nan), valid, np.zeros(N, dtype=int), valid)
    in_bounds = ((tau >= robot.tension_min_n) & (tau <= robot.tension_max_n)).all(axis=1)
    meta = {
        **robot_metadata(robot),
        "seed": int(seed),
        "errors_file": None if errors is None else errors.source,
        "errors": None if errors is None else errors.document,
        "trajectory": description,
        "samples": int(N),
        "statics_not_converged": 0,
        "slack_samples": int(res.slack.any(axis=1).sum()),
        "outside_tension_bounds": int((~in_bounds).sum()),
        "tension_bounds_n": [robot.tension_min_n, robot.tension_max_n],
        "simulator": "dynamic",
        "dynamics": {**res.settings, **extra},
        "motion_summary": motion_summary(res.t, X, res.twist_body, tau),
        **smeta,
    }
    from cablepose.sim.tensions import tension_readings, tension_stream_metadata

    tau_meas = tension_readings(robot, res.t, tau, errors, seed)
    if tau_meas is not None:
        meta["tension_stream"] = tension_stream_metadata(robot)
    return Simulation(res.t, X, tau, clean, Z, st, meta, twist_body=res.twist_body, measured_tensions_n=tau_meas)


#: The default swing (SPEC section 10: a calm start, big two-axis swings, calm), as people swing
#: the prototype: nudged at t = 0 (``SWING_PUSHES``, 3 deg), then pumped by a hand at the swing's
#: own frequency (``PumpingHand``, at most 6 N per axis) towards the target amplitudes of
#: ``SWING_HAND_SCHEDULE`` (rows: time in the cycle s, roll deg, pitch deg; NaN: hands off, a
#: free decay): a roll swing to +-35 deg, calmed, a pitch swing to +-25 deg, calmed, a roll swing
#: to +-35 deg, released at 36 s. One axis at a time: on this platform a swing about both axes at
#: once slackens a cable from about +-8 deg per axis (the tension oscillates at the sum of the two
#: frequencies), while a planar roll swing stays taut to about +-35 deg and a pitch swing to
#: about +-25 deg. The pattern repeats every ``SWING_CYCLE_S`` on longer runs. Over 49 s at
#: 100 Hz (``experiments/dynamics_integrators.py --regimes``, ``motion_summary`` in the metadata;
#: SPEC's log in brackets): roll +-36 deg at 1.53 Hz, pitch +-25.5 deg at 1.88 Hz (+-30-40 deg at
#: 1.5-2 Hz), speed mean 0.49 m/s (0.41), p95 1.19 (1.07), peak 1.44 (1.5), angular rate mean
#: 127 deg/s (146), peak 397 (420), tensions 0-138 N (2.7-132) with a slack cable on 3.8% of the
#: samples (one cable slack at times), the vertical bounce at twice the swing frequency (3.0 Hz
#: on the roll swings, 3.7 on the pitch swing; 3.7).
SWING_PUSHES = ((0.0, (3.0, 3.0, 1.0)),)
SWING_HAND_SCHEDULE = (
    (0.0, 3.0, 1.0), (3.0, 3.0, 1.0), (7.0, 30.0, 1.0), (11.0, 35.0, 1.0), (13.0, 24.0, 1.0), (15.0, 6.0, 2.0),
    (17.0, 3.0, 4.0), (20.0, 3.0, 22.0), (24.0, 3.0, 25.0), (27.0, 3.0, 6.0), (29.0, 6.0, 2.0), (33.0, 30.0, 1.0),
    (36.0, 35.0, 1.0), (37.0, np.nan, np.nan), (49.0, np.nan, np.nan),
)
SWING_CYCLE_S = 49.0
SWING_HAND_MAX_FORCE_N = 6.0
SWING_HAND_YAW_HOLD_N_M = 1.0


def swing_hand(robot: Robot, X_eq, freqs, shapes, schedule=SWING_HAND_SCHEDULE, cycle_s: float | None = SWING_CYCLE_S,
               max_force_n: float = SWING_HAND_MAX_FORCE_N, yaw_hold_n_m: float = SWING_HAND_YAW_HOLD_N_M,
               amplitude_deg=None, taut_rad=None) -> PumpingHand:
    """The :class:`PumpingHand` of a swing about the equilibrium ``X_eq`` with swing modes
    ``freqs``, ``shapes`` (:func:`swing_modes`): the roll and pitch mode frequencies are those
    of the modes that rotate about body x and y. ``amplitude_deg`` (roll, pitch) rescales the
    schedule so that its largest targets are these; ``taut_rad`` (roll, pitch, yaw;
    :func:`taut_amplitudes_rad`) caps every target at what keeps the cables taut."""
    sch = np.array(schedule, dtype=float)
    if amplitude_deg is not None:
        amp = np.asarray(amplitude_deg, dtype=float)
        if amp.shape != (2,) or np.any(amp < 0) or not np.all(np.isfinite(amp)):
            raise ValueError(f"amplitude_deg: expected (roll, pitch) >= 0, got {amplitude_deg!r}")
        top = np.nanmax(sch[:, 1:], axis=0)
        sch[:, 1:] *= np.divide(amp, top, out=np.zeros(2), where=top > 0)
    if taut_rad is not None:
        sch[:, 1:] = np.minimum(sch[:, 1:], np.degrees(np.asarray(taut_rad, dtype=float)[:2]))  # NaN stays NaN
    omega = [np.nan, np.nan]
    for axis, k in swing_mode_axes(freqs, shapes).items():
        if axis < 2:
            omega[axis] = 2 * np.pi * float(freqs[k])
    if not np.all(np.isfinite(omega)):
        raise DynamicsError("no swing mode about the body x or y axis at this pose; cannot pump the swing")
    return PumpingHand(sch, cycle_s, (float(X_eq[3]), float(X_eq[4])), (omega[0], omega[1]), max_force_n=max_force_n,
                       yaw_hold_n_m=yaw_hold_n_m)


def simulate_swing(robot: Robot, duration_s: float, rate_hz: float, errors=None, seed: int = 0, streams=None, *,
                   center=(0.0, 0.0, 0.5, 0.0), pushes=SWING_PUSHES, cycle_s: float | None = SWING_CYCLE_S,
                   hand="default", amplitude_deg=None, params: CableParameters | None = None,
                   method: str = "LSODA", rtol: float = 1e-8, progress: bool = False):
    """Free swing with the winches locked: rest lengths from the statics at ``center``
    (x, y, z, yaw), the platform at that equilibrium at t = 0, pushes ``(time s, (roll,
    pitch, yaw) mode amplitudes in deg)`` that start the swing modes (an instantaneous
    velocity change along the linearized mode shapes; the response is the full nonlinear
    model), repeated every ``cycle_s`` (None: once); a push at time 0 sets the start velocity.
    ``hand``: "default" (a :class:`PumpingHand` following ``SWING_HAND_SCHEDULE``, repeated
    every ``cycle_s``, its largest targets rescaled to ``amplitude_deg`` (roll, pitch) if
    given), None (no hand: the pushes alone), a schedule (rows t s, roll deg, pitch deg) or a
    PumpingHand. Returns a Simulation."""
    _check_run(duration_s, rate_hz)
    if cycle_s is not None and not (np.isfinite(cycle_s) and cycle_s > 0):
        raise ValueError(f"cycle_s must be finite and > 0 (or None), got {cycle_s}")
    params = cable_parameters(robot) if params is None else params
    X_eq, rest, _ = _locked_at(robot, center, params)
    freqs, shapes = swing_modes(robot, X_eq, rest, params)
    # what the cables allow: pushes and the hand's targets are capped at the amplitudes that keep
    # every cable taut (the prototype's defaults are far below them; a 6+-cable robot's are small)
    taut = taut_amplitudes_rad(robot, X_eq, rest, params, freqs, shapes)
    if isinstance(hand, str):
        if hand != "default":
            raise ValueError(f"hand: expected 'default', None, a schedule or a PumpingHand, got {hand!r}")
        hand = swing_hand(robot, X_eq, freqs, shapes, cycle_s=cycle_s, amplitude_deg=amplitude_deg,
                          taut_rad=taut)
    elif hand is not None and not isinstance(hand, PumpingHand):
        hand = swing_hand(robot, X_eq, freqs, shapes, schedule=hand, cycle_s=cycle_s, amplitude_deg=amplitude_deg,
                          taut_rad=taut)
    elif amplitude_deg is not None:
        raise ValueError("amplitude_deg rescales the hand's schedule: give hand='default' or a schedule")
    y0 = initial_state(robot, X_eq)
    impulses = []
    cycles = 1 if cycle_s is None else int(np.ceil(duration_s / cycle_s))
    push_scales = []
    for c in range(cycles):
        for t_push, amp_deg in pushes:
            tk = float(t_push) + (0.0 if cycle_s is None else c * cycle_s)
            if tk >= duration_s:
                continue
            amp = np.deg2rad(np.asarray(amp_deg, dtype=float))
            if amp.shape != (3,):
                raise ValueError(f"expected three amplitudes (roll, pitch, yaw), got {amp_deg!r}")
            load = float(np.sum(np.abs(amp) / taut))  # 1: the summed tension swings reach the taut share
            scale = 1.0 if load <= 1.0 else 1.0 / load
            push_scales.append(scale)
            dv = _modal_velocity(freqs, shapes, scale * amp)
            if tk == 0.0:
                y0[7:13] += dv
            else:
                impulses.append((tk, dv[:3], dv[3:]))
    t = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    res = integrate(robot, y0, t, rest, params, method=method, rtol=rtol, progress=progress, impulses=impulses,
                    hand=hand)
    desc = {"kind": "swing", "winches": "locked", "center_xyz_yaw": [float(c) for c in center],
            "pushes_s_deg": [[float(f), [float(a) for a in amp]] for f, amp in pushes],
            "push_cycle_s": None if cycle_s is None else float(cycle_s),
            "excitation": "pushes" if hand is None else "pumping hand (PumpingHand) after the pushes",
            "taut_amplitude_deg": [float(np.degrees(a)) if np.isfinite(a) else None for a in taut],
            "push_scale": float(min(push_scales)) if push_scales else 1.0,
            "rate_hz": float(rate_hz), "duration_s": float(duration_s)}
    extra = {"mode": "locked",
             "swing_mode_frequencies_hz": sorted(float(freqs[k]) for k in swing_mode_axes(freqs, shapes).values()),
             "rest_lengths_m": [float(v) for v in rest.constant_m]}
    return _simulation(robot, res, errors, seed, streams, desc, extra)


def simulate_driven(robot: Robot, trajectory, rate_hz: float, errors=None, seed: int = 0, streams=None, *,
                    duration_s: float | None = None, params: CableParameters | None = None,
                    method: str = "LSODA", rtol: float = 1e-8, progress: bool = False):
    """Driven winches: the rest lengths follow the statics along ``trajectory`` (controlled
    coordinates over time, e.g. :func:`cablepose.sim.trajectories.driven_paper_trajectory`:
    l0 = l EA / (EA + tau) at each commanded pose, a C2 cubic spline in time); the platform
    starts at rest at the first pose's equilibrium and its swing follows from the dynamics.
    ``duration_s`` truncates the run (default: the whole trajectory). Returns a Simulation."""
    params = cable_parameters(robot) if params is None else params
    tt = np.asarray(trajectory.t, dtype=float)
    t_end = tt[-1] if duration_s is None else min(float(duration_s), tt[-1])
    _check_run(t_end - tt[0], rate_hz)
    keep = tt <= t_end + 2.0  # a margin for the spline's end conditions
    C = _as_controlled(robot, trajectory.controlled[keep])
    st = solve_statics(robot, C, path_spacing_m=0.005)
    if not st.converged.all():
        k = int(np.flatnonzero(~st.converged)[0])
        raise DynamicsError(f"statics did not converge at t = {tt[keep][k]:.3f} s of the commanded path "
                            f"({st.converged.size - int(st.converged.sum())} samples); cannot command the winches")
    # a negative statics tension: that cable cannot hold the commanded pose; its rest length comes
    # out longer than the cable (l0 > l, slack) and the dynamics find the pose the others hold
    commanded_slack = (st.tensions_n <= 0).any(axis=1)
    if np.any(st.tensions_n <= -0.5 * params.axial_stiffness_n):
        raise DynamicsError("the commanded path needs a cable to push by more than half its axial stiffness")
    R = rotation_from_rpy(st.xyz_rpy[:, 3:])
    lengths = cable_kinematics(robot, R, st.xyz_rpy[:, :3], jacobians=False).length_m
    l0 = rest_lengths_for(lengths, st.tensions_n, params.axial_stiffness_n)
    rest = RestLengths.driven(tt[keep], l0)
    y0 = initial_state(robot, st.xyz_rpy[0])
    t = tt[0] + np.arange(int(round((t_end - tt[0]) * rate_hz)) + 1) / rate_hz
    res = integrate(robot, y0, t, rest, params, method=method, rtol=rtol, progress=progress)
    desc = {**trajectory.description, "winches": "driven", "duration_s": float(t_end - tt[0]),
            "output_rate_hz": float(rate_hz)}
    extra = {"mode": "driven", "rest_lengths": "statics along the commanded path, l0 = l EA / (EA + tau), "
                                               "cubic spline in time",
             "commanded_slack_samples": int(commanded_slack[tt[keep] <= t_end].sum()),
             "commanded_path_samples": int((tt[keep] <= t_end).sum())}
    return _simulation(robot, res, errors, seed, streams, desc, extra)


def _check_run(duration_s, rate_hz):
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be finite and > 0, got {duration_s}")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")


def _locked_at(robot: Robot, center, params: CableParameters):
    X, l0, tau = _equilibrium(robot, center, params)
    return X, RestLengths.locked(l0), tau


def simulate_regime(robot: Robot, regime: str, duration_s: float, rate_hz: float = 100.0, errors=None,
                    seed: int = 0, streams=None, *, progress: bool = False, paths: str = "paper", **options):
    """One of the benchmark regimes as a :class:`cablepose.sim.simulate.Simulation`
    (``save_simulation`` writes it):

    - ``quasi_static``: the eq. 18 raster at 1 cm/s through the statics (the first
      ``duration_s`` of the 3650 s path);
    - ``driven``: the eq. 18 set-points driven point to point (0.3 m/s, 1 m/s^2, 1 s stops;
      ``driven_paper_trajectory``), dynamics with driven winches: residual swings at every stop;
    - ``swing``: a free swing with the winches locked at (0, 0, 0.5 m, yaw 0), pumped by a hand
      (``SWING_HAND_SCHEDULE``, ``simulate_swing``), like the prototype's log of SPEC section 10.

    ``options`` go to ``simulate_swing`` / ``simulate_driven`` (e.g. ``params``, ``rtol``,
    ``pushes``) or, for ``driven``, ``speed_mps``, ``accel_mps2``, ``dwell_s``, ``setpoints``
    to the trajectory.

    ``paths``: ``"paper"`` (default: the prototype's paths above) or ``"workspace"`` (any robot:
    the same set-points scaled into its workspace, ``workspace_setpoints``, and the swing locked
    at ``workspace_center``).
    """
    from cablepose.sim.simulate import simulate
    from cablepose.sim.trajectories import (driven_paper_trajectory, paper_trajectory, workspace_center,
                                            workspace_raster, workspace_setpoints)

    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; use one of {REGIMES}")
    if paths not in ("paper", "workspace"):
        raise ValueError(f"paths: expected 'paper' or 'workspace', got {paths!r}")
    _check_run(duration_s, rate_hz)
    if regime == "quasi_static":
        if options:
            raise ValueError(f"quasi_static takes no options, got {sorted(options)}")
        tr = (paper_trajectory(rate_hz=rate_hz, duration_s=duration_s) if paths == "paper" else
              workspace_raster(robot, rate_hz=rate_hz, speed_mps=0.01, duration_s=duration_s))
        sim = simulate(robot, tr, errors, seed=seed, streams=streams)
        sim.metadata["regime"] = regime
        return sim
    if regime == "swing":
        if paths == "workspace":
            options.setdefault("center", (*workspace_center(robot), 0.0))
        sim = simulate_swing(robot, duration_s, rate_hz, errors, seed, streams, progress=progress, **options)
    else:
        traj_keys = {"speed_mps", "accel_mps2", "dwell_s", "setpoints"}
        tkw = {k: options.pop(k) for k in list(options) if k in traj_keys}
        if paths == "workspace":
            tkw["points"] = workspace_setpoints(robot)
        tr = driven_paper_trajectory(rate_hz=max(50.0, min(rate_hz, 200.0)), **tkw)
        sim = simulate_driven(robot, tr, rate_hz, errors, seed, streams, duration_s=duration_s, progress=progress,
                              **options)
    sim.metadata["regime"] = regime
    return sim
