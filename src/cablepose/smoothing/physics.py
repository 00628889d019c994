"""The physics factors of a trajectory for the smoothers (issue 21): Newton-Euler between every
pair of consecutive WNOA states (``--dynamics``) and the static equilibrium of every pose
(``--statics``, quasi-static logs).

:class:`DynamicsTerms` evaluates :func:`cablepose.models.dynamics.dynamics_residual` on all
N - 1 intervals at once (vectorized numpy) and adds its Gauss-Newton blocks to the compiled
chain system of :class:`cablepose.smoothing.chain.ChainProblem` (each interval couples states k
and k+1 only: two diagonal blocks and one upper block, so the system stays block
tridiagonal). :meth:`DynamicsTerms.factors` gives the same terms as GTSAM
:class:`cablepose.factors.physics_factors.DynamicsFactor` objects for the GTSAM path (and for a
user's own graph through ``extra_factors``, :mod:`cablepose.smoothing.user_factors`), which costs
a Python callback per interval and iteration. :class:`StaticsTerms` does the same with
:func:`cablepose.models.statics.statics_residual` on every pose (unary: the pose block of each
diagonal block). :class:`PhysicsTerms` is the smoother's set of them.

An interval whose model is invalid at the current states (cable geometry) contributes nothing
at that iteration.

The centre of mass as one estimated variable (``DynamicsTerms(estimate_com=True)``): a wrong
centre of mass is one bias shared by every interval, which counted as white noise per interval
weighs more the longer the log. Estimated instead, dr_G (platform frame, prior N(0, the robot
file's ``center_of_mass_std_m``)) is shared by every Newton-Euler residual, its estimated
components (``COM_AXES``: x and y; z stays at the file's value, its std in each row's noise) held
in ``ChainValues.c``; the per-interval noise then leaves their share out (mass, inertia and the
declared model error stay). Its columns couple every state: they enter the chain system as
coupling blocks (:class:`cablepose.smoothing.chain.GlobalBlocks`) that the chain solve eliminates
by a Schur complement of its columns (the banded factorization is kept). The statics
rows of the same smoother (``StaticsTerms(share_com=True)``) use the same offset, their noise
without its share too. Without the dynamics factor the statics rows own it
(``StaticsTerms(share_com=True, own_prior=True)``: its prior is theirs; the compiled pass
:func:`cablepose.smoothing.chain_kernels.statics_assemble_com` adds its columns, the GTSAM engine
puts it on :data:`COM_KEY`): a wrong centre of mass in the robot file is one bias of every row,
which counted as white noise per row the smoother averaged into a confident wrong answer.
"""

from __future__ import annotations

import dataclasses
import functools

import gtsam
import numpy as np

from cablepose.factors.physics_factors import DynamicsFactor, StaticsFactor
from cablepose.models.dynamics import DynamicsResidual, dynamics_residual, dynamics_residual_chain, dynamics_rows
from cablepose.models.robot import Robot
from cablepose.models.statics import GRAVITY_MPS2, statics_residual, statics_sigmas
from cablepose.smoothing.chain import GlobalBlocks
from cablepose.smoothing import chain_kernels
from cablepose.smoothing.dynamics_kernels import dynamics_assemble, dynamics_parameters, kernel_geometry
from cablepose.smoothing.motion import pose_key, twist_key
from cablepose.solvers.kernels import available, geometry_cached, resolve, statics_residual_rows

__all__ = ["DynamicsTerms", "StaticsTerms", "PhysicsTerms", "DYNAMICS_CORRELATION_S", "DYNAMICS_PENALTY_STRETCH_S",
           "COM_AXES", "COM_KEY", "com_offset", "penalty_stretch_scale", "statics_correlation_scale"]

#: correlation time of the Newton-Euler rows' model error (s): intervals shorter than it share
#: its information (``dynamics_residual``'s ``correlation_s``). Measured on a 12 s swing at 1 kHz
#: (10 Hz AHRS, sl), with the robot file off by +2% mass and 5 mm centre of mass: counted per
#: 1 ms interval the same error made the dynamics 22% worse than none in position; 100 Hz logs
#: (dt = 10 ms) are unchanged.
DYNAMICS_CORRELATION_S = 0.01


def statics_correlation_scale(t) -> np.ndarray:
    """(N,) factor >= 1 on the statics rows' noise of a smoother with the dynamics factor: sqrt(
    DYNAMICS_CORRELATION_S / dt_k), dt_k the mean of sample k's two intervals, where that is above
    1. The statics rows are the Newton-Euler rows at rest, with the same model error: on a log
    faster than 1 / DYNAMICS_CORRELATION_S they share its information per correlation time like
    the Newton-Euler rows (100 Hz logs unchanged). Counted per sample, on the quasi-static path at
    1 kHz (``realistic`` errors, AHRS at 100 Hz) the 20,001 statics rows outweighed the rest and
    sl with the dynamics was 1.06x the smoother's error without it (0.66x shared)."""
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return np.ones(t.size)
    dt = np.diff(t)
    dtk = np.concatenate([dt[:1], 0.5 * (dt[1:] + dt[:-1]), dt[-1:]])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(np.maximum(1.0, DYNAMICS_CORRELATION_S / np.maximum(dtk, 1e-12)))


#: a cable's negative-tension penalty that is active over a contiguous stretch of intervals longer
#: than this (s) counts, over that stretch, as this long a stretch's information (its deficit std
#: times sqrt(duration / DYNAMICS_PENALTY_STRETCH_S), :func:`penalty_stretch_scale`, held with the
#: noise through a solve): a least-squares tension that stays below zero for seconds is one bias
#: (the model near the cable's slack boundary, a wrong mass or centre of mass), not independent
#: evidence per interval. Measured at the dynamics solution: on the simulator's swing (100 Hz, sl
#: and li) the penalty is active on 11-21% of the intervals in runs of median 2 and at most 15
#: intervals (0.15 s), each a fraction of its std; on the quasi-static path (Table 3 Gaussian
#: errors, li), whose exact equilibrium holds cable 4 at -2.5 to 0 N on 61% of the rows, in one run
#: of 968 intervals, which counted as white pulled li's yaw off (rotation 1.11x the smoother's
#: without the dynamics, right file or not).
DYNAMICS_PENALTY_STRETCH_S = 0.5


def penalty_stretch_scale(tensions_n, dt_s, tension_floor_n: float = 0.0,
                          stretch_s: float | None = None) -> np.ndarray:
    """(M, n) factor >= 1 on each interval's tension-deficit std: sqrt(duration / ``stretch_s``)
    on the intervals of a contiguous run of a cable's least-squares tension ``tensions_n`` (M, n)
    below ``tension_floor_n`` whose duration (sum of ``dt_s`` (M,)) exceeds ``stretch_s``
    (default DYNAMICS_PENALTY_STRETCH_S; inf: none); 1 elsewhere (NaN tensions end a run)."""
    stretch_s = DYNAMICS_PENALTY_STRETCH_S if stretch_s is None else float(stretch_s)
    tau = np.asarray(tensions_n, dtype=float)
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (tau.shape[0],))
    out = np.ones(tau.shape)
    if not np.isfinite(stretch_s) or tau.size == 0:
        return out
    with np.errstate(invalid="ignore"):
        active = tau < tension_floor_n
    t_end = np.concatenate([[0.0], np.cumsum(dt)])
    for i in range(tau.shape[1]):
        edges = np.diff(np.concatenate([[0], active[:, i].astype(np.int8), [0]]))
        start, end = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        duration = t_end[end] - t_end[start]
        for a, b, d in zip(start[duration > stretch_s], end[duration > stretch_s], duration[duration > stretch_s]):
            out[a:b, i] = np.sqrt(d / stretch_s)
    return out


#: the GTSAM key of the statics rows' shared centre-of-mass offset (a Vector of its estimated
#: components) on the GTSAM engine; the compiled chain holds it in ``ChainValues.c``
COM_KEY = gtsam.symbol("c", 0)

#: the components of the centre-of-mass offset the smoother estimates (platform x and y): z,
#: the offset along the platform's axis, mostly takes up the forces the model lacks (12-18 mm on
#: the simulator's swing with the right file) and moves the equilibrium only through the tilt
#: (sin(tilt) times it); it stays at the file's value with its std in each row's noise
COM_AXES = (0, 1)


def com_offset(c, axes) -> np.ndarray:
    """The offset (3,) whose components ``axes`` are ``c`` (the estimated ones) and the others 0."""
    out = np.zeros(3)
    if c is not None and len(c) == len(axes) and len(axes):
        out[list(axes)] = np.asarray(c, dtype=float)
    return out


class DynamicsTerms:
    """Newton-Euler terms of samples 0..N-1 taken at times ``t`` (WNOA states)."""

    def __init__(self, robot: Robot, t, min_dt_s: float = 1e-6, tension_floor_n: float = 0.0,
                 kernel: str | None = None, estimate_com: bool = False, com_axes=(0, 1, 2)):
        if robot.n_cables >= 6:
            raise ValueError(f"dynamics: a robot with {robot.n_cables} >= 6 cables balances any wrench")
        self.robot = robot
        t = np.asarray(t, dtype=float)
        self.N = t.size
        self.dt = np.maximum(np.diff(t), min_dt_s)
        self.rows = dynamics_rows(robot)
        self.tension_floor_n = float(tension_floor_n)
        #: Levenberg-Marquardt damping of the physics blocks (lambda diag(J^T J) added to the
        #: system, not to the cost: the solution is the same, the steps shorter where the
        #: one-sided tension penalty makes the Gauss-Newton model overshoot): raised when the last
        #: step needed halving (more than one cost evaluation between linearizations), lowered
        #: when it did not
        self.damping = 0.0
        self._costs = 0
        #: the negative-tension penalty rows on (off: the projected Newton-Euler rows alone)
        self.penalty = True
        #: intervals left out (their model invalid) at the last evaluation
        self.invalid = 0
        #: "numba": the compiled twin (:mod:`cablepose.smoothing.dynamics_kernels`, one loop
        #: over the intervals assembling straight into the chain system), "numpy": the model
        #: functions of :mod:`cablepose.models.dynamics` (the reference); default numba when
        #: importable
        self.kernel = resolve(kernel)
        if self.kernel == "numba":
            self._geo = kernel_geometry(robot)
            self._prm = dynamics_parameters(robot)
            self._dt = np.ascontiguousarray(self.dt)
        #: the noise of the last linearization, held for the cost of the steps from it: (M, 6 + n),
        #: the wrench noise and each cable's tension-deficit std (``dynamics_residual``'s ``sigmas``)
        self.sigmas = None
        #: the centre-of-mass offset dr_G is an estimated variable: its components ``com_axes``
        #: (platform frame, 0 1 2 = x y z) are global columns, prior N(0, ``center_of_mass_std_m``),
        #: the others stay at the file's with their std in each row's noise (their exact linear
        #: effect, ``dynamics_residual``'s ``com_pinned_std_m``); none when the file declares an
        #: exact centre of mass
        self.com_std_m = float(robot.center_of_mass_std_m)
        axes = tuple(sorted({int(a) for a in com_axes}))
        if not set(axes) <= {0, 1, 2}:
            raise ValueError(f"com_axes: expected platform axes among 0, 1, 2, got {com_axes!r}")
        self.com_axes = axes if estimate_com and self.com_std_m > 0 else ()
        self.n_global = len(self.com_axes)
        self.com_pinned_std_m = (np.array([0.0 if a in self.com_axes else self.com_std_m for a in range(3)])
                                 if self.n_global else None)

    def __len__(self) -> int:
        return max(self.N - 1, 0)

    def _hold_noise(self, res: DynamicsResidual) -> None:
        """Hold the wrench noise (M, 6) and each cable's tension-deficit std (M, n) of ``res``, the
        latter times :func:`penalty_stretch_scale` of its least-squares tensions."""
        pen = res.penalty_std_n * penalty_stretch_scale(res.tensions_n, self.dt, self.tension_floor_n)
        held = np.concatenate([res.sigmas, pen], axis=1)
        self.sigmas = np.where(np.isfinite(held), held, np.nanmedian(held, axis=0))

    def _ensure_held(self, R, p, W, com) -> None:
        """Evaluate and hold the noise at these states (a residual pass) unless it is held: the
        first linearization of a solve then uses the held noise like every later cost."""
        if self.sigmas is not None or self.N < 2:
            return
        if self.kernel == "numba":
            self._hold_noise(self.compiled(R, p, W, False, com=com)[1])
        else:
            self._hold_noise(self.residual(R, p, W, False, com))

    def describe(self) -> str:
        return f"dynamics factor on {len(self)} interval(s)"

    def refresh(self) -> None:
        """Evaluate the noise again at the next linearization (between solves)."""
        self.sigmas = None
        self.damping, self._costs = 0.0, 0

    def _com(self, values) -> np.ndarray | None:
        """The centre-of-mass offset (3,) of ``values`` (its estimated components from
        ``values.c``, the others 0; None when it is not estimated)."""
        if not self.n_global:
            return None
        return com_offset(getattr(values, "c", None), self.com_axes)

    def prior_cost(self, c) -> float:
        """0.5 |dr_G|^2 / std^2: the offset's prior (its pinned components are 0)."""
        return 0.0 if c is None else 0.5 * float(c @ c) / self.com_std_m**2

    def residual(self, R, p, W, jacobians: bool, com=None):
        """The noise is evaluated at the first linearization after :meth:`refresh` and held: every
        cost and linearization of one Gauss-Newton solve then uses the same noise (its cost
        decreases are comparable). ``com``: the centre-of-mass offset (estimated)."""
        est = com is not None
        res = dynamics_residual_chain(self.robot, R, p, W, self.dt, jacobians=jacobians, sigmas=self.sigmas,
                                      correlation_s=DYNAMICS_CORRELATION_S,
                                      tension_floor_n=self.tension_floor_n if self.penalty else -np.inf,
                                      com_offset_m=com, com_jacobian=est and jacobians,
                                      com_std_m=0.0 if est else None, penalty_com_std_m=self.com_std_m if est else None,
                                      com_pinned_std_m=self.com_pinned_std_m if est else None)
        if self.sigmas is None and jacobians:
            # the wrench noise (M, 6) and each cable's tension-deficit std (M, n), held together
            self._hold_noise(res)
        return res

    def compiled(self, R, p, W, jacobians: bool, D=None, U=None, g=None, damping: float = 0.0,
                 store_jacobians: bool = False, com=None, glob=None):
        """The compiled twin of :meth:`residual` (and, with ``jacobians``, of the blocks of
        :meth:`add_to_chain`, added to D, U, g, and with ``com`` to ``glob``): (cost,
        DynamicsResidual); the noise held as :meth:`residual` holds it. ``store_jacobians``: the
        DynamicsResidual's ``jacobians`` (and ``com_jacobian``) too (for the tests)."""
        N, M, n = self.N, self.N - 1, self.robot.n_cables
        R = np.ascontiguousarray(R, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        W = np.ascontiguousarray(W, dtype=float)
        res, tau = np.empty((M, 6 + n)), np.empty((M, n))
        sig, pen, ok = np.empty((M, 6)), np.empty((M, n)), np.empty(M, dtype=np.bool_)
        J = np.empty((M, 6 + n, 24) if store_jacobians else (1, 1, 1))
        if D is None:  # the blocks are not wanted: the kernel adds them to scratch arrays
            D, U, g = ((np.zeros((N, 12, 12)), np.zeros((M, 12, 12)), np.zeros((N, 12))) if jacobians else
                       (np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), np.zeros((1, 1))))
        use_held = self.sigmas is not None
        held = self.sigmas if use_held else np.zeros((1, 6 + n))
        floor = self.tension_floor_n if self.penalty else -np.inf
        prm = self._prm
        com_jac = com is not None and jacobians
        if com is not None:  # r_G = the file's + the offset; the pinned components' share in the noise
            prm = prm.copy()
            prm[2:5] += com
            prm[16] = 0.0
            prm[20:23] = self.com_pinned_std_m
        full = None  # the kernel's 3 offset columns, when fewer are estimated or none are wanted
        if com_jac and (glob is None or self.n_global < 3):
            full = GlobalBlocks.zeros(N, 12, 3)
        src = full if full is not None else glob
        Cb, Hcc, gcc = (src.C, src.H, src.g) if com_jac else (np.zeros((1, 1, 1)), np.zeros((1, 1)), np.zeros(1))
        Jc = np.empty((M, 6 + n, 3) if store_jacobians and com_jac else (1, 1, 1))
        cost = dynamics_assemble(R, p, W, self._dt, *self._geo, prm, DYNAMICS_CORRELATION_S, floor, held,
                                 use_held, jacobians, float(damping), D, U, g, res, tau, sig, pen, ok,
                                 store_jacobians, J, com_jac, Cb, Hcc, gcc, Jc)
        if full is not None and glob is not None:  # the estimated components' columns into glob
            ax = list(self.com_axes)
            glob.C[:, :, :len(ax)] += full.C[:, :, ax]
            glob.H[:len(ax), :len(ax)] += full.H[np.ix_(ax, ax)]
            glob.g[:len(ax)] += full.g[ax]
        jac = (J[..., :6], J[..., 6:12], J[..., 12:18], J[..., 18:]) if store_jacobians else None
        out = DynamicsResidual(res, jac, tau, sig, ok, pen, Jc if store_jacobians and com_jac else None)
        if self.sigmas is None and jacobians:
            self._hold_noise(out)
        return float(cost), out

    def cost(self, values) -> float:
        """0.5 sum of the squared unit-noise rows at ``values`` (a ChainValues)."""
        if self.N < 2:
            return 0.0
        self._costs += 1
        com = self._com(values)
        self._ensure_held(values.R, values.p, values.W, com)
        if self.kernel == "numba":
            return self.compiled(values.R, values.p, values.W, False, com=com)[0] + self.prior_cost(com)
        res = self.residual(values.R, values.p, values.W, False, com)
        r = np.where(res.valid[:, None], res.residual, 0.0)
        return 0.5 * float(np.sum(r * r)) + self.prior_cost(com)

    def add_to_chain(self, values, D: np.ndarray, U: np.ndarray, g: np.ndarray, glob=None) -> float:
        """Add the Gauss-Newton blocks (J^T J into D and U, -J^T r into g; H delta = g) of every
        interval at ``values`` (a :class:`cablepose.smoothing.chain.ChainValues` with twists),
        and with the centre of mass estimated its columns and prior into ``glob`` (a
        :class:`cablepose.smoothing.chain.GlobalBlocks`); returns their cost."""
        if self.N < 2:
            return 0.0
        if self._costs > 2:
            self.damping = max(1e-3, 4.0 * self.damping)
        elif self._costs:
            self.damping = 0.0 if self.damping < 2e-3 else self.damping / 4.0
        self._costs = 0
        com = self._com(values)
        if com is not None:
            if glob is None:
                raise ValueError("DynamicsTerms: the centre of mass is estimated: add_to_chain needs its GlobalBlocks")
            info, G = 1.0 / self.com_std_m**2, self.n_global
            glob.H[:G, :G] += info * np.eye(G)
            glob.g[:G] -= info * com[list(self.com_axes)]
        self._ensure_held(values.R, values.p, values.W, com)
        if self.kernel == "numba":
            cost, res = self.compiled(values.R, values.p, values.W, True, D, U, g, self.damping, com=com, glob=glob)
            self.invalid = int((~res.valid).sum())
            return cost + self.prior_cost(com)
        res = self.residual(values.R, values.p, values.W, True, com)
        ok = res.valid
        self.invalid = int((~ok).sum())
        r = np.where(ok[:, None], res.residual, 0.0)
        Jp0, Jw0, Jp1, Jw1 = (np.where(ok[:, None, None], J, 0.0) for J in res.jacobians)
        A = np.concatenate([Jp0, Jw0], axis=2)  # (M, r, 12): state k
        B = np.concatenate([Jp1, Jw1], axis=2)  # state k+1
        AT, BT = A.transpose(0, 2, 1), B.transpose(0, 2, 1)
        AA = AT @ A
        BB = BT @ B
        D[:-1] += AA
        D[1:] += BB
        if self.damping:
            i = np.arange(A.shape[2])
            D[:-1, i, i] += self.damping * AA[:, i, i]
            D[1:, i, i] += self.damping * BB[:, i, i]
        U += AT @ B
        g[:-1] -= (AT @ r[..., None])[..., 0]
        g[1:] -= (BT @ r[..., None])[..., 0]
        if com is not None:
            Jc = np.where(ok[:, None, None], res.com_jacobian[:, :, list(self.com_axes)], 0.0)  # (M, r, G)
            G = self.n_global
            glob.C[:-1, :, :G] += AT @ Jc
            glob.C[1:, :, :G] += BT @ Jc
            glob.H[:G, :G] += np.einsum("mri,mrj->ij", Jc, Jc)
            glob.g[:G] -= np.einsum("mri,mr->i", Jc, r)
        return 0.5 * float(np.sum(r * r)) + self.prior_cost(com)

    def variance_factor(self, values) -> float:
        """The projected Newton-Euler rows' mean squared whitened residual per degree of freedom
        (6 - n per interval) at ``values`` with the held noise: above 1 the model error is larger
        than the declared noise (on the simulator's swing: cable elasticity, damping, the hand)."""
        if self.N < 2:
            return float("nan")
        com = self._com(values)
        res = (self.compiled(values.R, values.p, values.W, False, com=com)[1] if self.kernel == "numba"
               else self.residual(values.R, values.p, values.W, False, com))
        e = res.residual[res.valid, :6]
        dof = (6 - self.robot.n_cables) * e.shape[0]
        return float(np.sum(e * e) / dof) if dof else float("nan")

    def hold(self, R, p, W) -> None:
        """Evaluate and hold the noise at these states unless it is held (the GTSAM path's
        linearization: its factors read it)."""
        self._ensure_held(R, p, W, None)

    def _held(self, k: int):
        return None if self.sigmas is None else self.sigmas[k:k + 1]

    def factors(self, held: bool = False) -> gtsam.NonlinearFactorGraph:
        """The same terms as GTSAM factors (one :class:`DynamicsFactor` per interval); ``held``:
        they read this object's held noise (as the compiled chain's blocks), else each
        evaluates its own."""
        g = gtsam.NonlinearFactorGraph()
        for k in range(len(self)):
            g.add(DynamicsFactor(pose_key(k), twist_key(k), pose_key(k + 1), twist_key(k + 1), float(self.dt[k]),
                                 self.robot, tension_floor_n=self.tension_floor_n, correlation_s=DYNAMICS_CORRELATION_S,
                                 sigmas=functools.partial(self._held, k) if held else None))
        return g


def _statics_residual(robot: Robot, R, p, jacobians: bool, tension_floor_n: float = 0.0, sigmas=None):
    """:func:`~cablepose.models.statics.statics_residual`, compiled when numba is importable
    (:func:`~cablepose.solvers.kernels.statics_residual_rows`, equal to rounding)."""
    if available():
        return statics_residual_rows(robot, R, p, jacobians=jacobians, tension_floor_n=tension_floor_n, sigmas=sigmas)
    return statics_residual(robot, R, p, jacobians=jacobians, tension_floor_n=tension_floor_n, sigmas=sigmas)


class StaticsTerms:
    """The statics rows of every pose of samples 0..N-1 (quasi-static logs), vectorized.
    ``sigmas`` (N, 6): each pose's std per unit weight of the equilibrium rows (None: the robot's
    :func:`~cablepose.models.statics.statics_sigmas`; inf: no statics rows on that pose)."""

    def __init__(self, robot: Robot, N: int, sigmas=None, share_com: bool = False, com_axes=(0, 1, 2),
                 own_prior: bool = False):
        if robot.n_cables >= 6:
            raise ValueError(f"statics: a robot with {robot.n_cables} >= 6 cables balances any wrench")
        self.robot, self.N = robot, int(N)
        self.on = np.ones(self.N, dtype=bool)
        self.sigmas = None
        if sigmas is not None:
            sig = np.asarray(sigmas, dtype=float).reshape(self.N, 6)
            self.on = np.isfinite(sig).all(axis=1)
            self.sigmas = np.where(self.on[:, None], sig, 1.0)
        self.invalid = 0
        self.penalty = True
        #: ``share_com``: the rows use the dynamics factor's estimated centre-of-mass offset
        #: (its components ``com_axes`` in ``ChainValues.c``; its prior is the dynamics terms'),
        #: and their Jacobian w.r.t. it
        self.com_axes = tuple(sorted({int(a) for a in com_axes})) if share_com else ()
        self.n_global = len(self.com_axes)
        #: ``own_prior``: the offset is the statics rows' own (a smoother without the dynamics
        #: factor): its prior N(0, the file's ``center_of_mass_std_m``) is theirs to add
        self.com_std_m = float(robot.center_of_mass_std_m)
        self.own_prior = bool(own_prior) and self.n_global > 0 and self.com_std_m > 0
        self._whitening = None  # the compiled rows' constant arguments (built at their first use)

    def _shares(self, values) -> bool:
        c = getattr(values, "c", None)
        return bool(self.n_global) and c is not None and len(c) == self.n_global

    def _robot(self, values) -> Robot:
        if not self._shares(values):
            return self.robot
        return dataclasses.replace(self.robot, center_of_mass_m=self.robot.center_of_mass_m
                                   + com_offset(values.c, self.com_axes))

    def _com_jacobian(self, values, ok) -> np.ndarray:
        """d rows / d dr_G (N, 6 + n, 3): the Newton-Euler rows at rest (zero twists, the same pose
        at both ends) with the statics' noise and tension-deficit std held are the statics rows
        (``tests/test_physics_dynamics.py::test_at_rest_it_is_the_statics_residual``)."""
        n, mg = self.robot.n_cables, self.robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
        sig = (np.broadcast_to(statics_sigmas(self.robot), (self.N, 6)) if self.sigmas is None else self.sigmas)
        s_pen = (np.full((self.N, n), self.robot.statics_force_std_n) if self.sigmas is None
                 else np.repeat(sig[:, :1] * mg, n, axis=1))
        zero = np.zeros((self.N, 6))
        d = dynamics_residual(self.robot, values.R, values.p, zero, values.R, values.p, zero, 1.0, jacobians=False,
                              tension_floor_n=0.0 if self.penalty else -np.inf,
                              sigmas=np.concatenate([sig, s_pen], axis=1),
                              com_offset_m=com_offset(values.c, self.com_axes), com_jacobian=True)
        return np.where((ok & d.valid)[:, None, None], d.com_jacobian, 0.0)

    def __len__(self) -> int:
        return self.N

    def describe(self) -> str:
        return f"statics factor on {self.N} pose(s)"

    def refresh(self) -> None:
        pass

    def hold(self, R, p, W) -> None:
        pass

    def prior_cost(self, values) -> float:
        """0.5 |dr_G|^2 / std^2 when the offset's prior is these rows' own, else 0."""
        if not (self.own_prior and self._shares(values)):
            return 0.0
        c = np.asarray(values.c, dtype=float)
        return 0.5 * float(c @ c) / self.com_std_m**2

    def _add_prior(self, values, glob) -> None:
        if self.own_prior and self._shares(values):
            info = 1.0 / self.com_std_m**2
            glob.H[:self.n_global, :self.n_global] += info * np.eye(self.n_global)
            glob.g[:self.n_global] -= info * np.asarray(values.c, dtype=float)

    def _compiled_rows(self, values, floor: float, jac: bool, D=None, g=None, glob=None) -> float:
        """The rows' cost in one compiled pass (:func:`cablepose.smoothing.chain_kernels.statics_assemble`:
        the poses without statics rows skipped, no Jacobians for the cost, J^T J and -J^T r added
        in place), equal to :func:`_statics_residual`'s rows to rounding; counts ``invalid``."""
        if self._whitening is None:  # per unit weight: 1 / std, and the penalty's std (N)
            mg = self.robot.mass_kg * float(np.linalg.norm(GRAVITY_MPS2))
            sig = (np.broadcast_to(statics_sigmas(self.robot), (self.N, 6)) if self.sigmas is None else self.sigmas)
            s_pen = (np.full(self.N, float(self.robot.statics_force_std_n)) if self.sigmas is None
                     else sig[:, 0] * mg)
            self._whitening = (np.ascontiguousarray(1.0 / sig), np.ascontiguousarray(s_pen, dtype=float), float(mg),
                               np.ascontiguousarray(self.on, dtype=np.bool_))
        Sst, s_pen, mg, on = self._whitening
        valid = np.empty(self.N, dtype=np.bool_)
        if not jac:
            D, g = np.zeros((1, 1, 1)), np.zeros((1, 1))
        rG = np.ascontiguousarray(self._robot(values).center_of_mass_m, dtype=float)
        if glob is not None:  # the shared offset's columns too
            G = self.n_global
            Cg = np.zeros((self.N, 6, G))
            Hg, gg = np.zeros((G, G)), np.zeros(G)
            cost = chain_kernels.statics_assemble_com(
                np.ascontiguousarray(values.R), np.ascontiguousarray(values.p), *geometry_cached(self.robot), rG, Sst,
                mg, float(floor), s_pen, on, np.asarray(self.com_axes, dtype=np.int64), D, g, Cg, Hg, gg, valid)
            glob.C[:, :6, :G] += Cg
            glob.H[:G, :G] += Hg
            glob.g[:G] += gg
            self.invalid = int((~valid).sum())
            return float(cost)
        cost = chain_kernels.statics_assemble(np.ascontiguousarray(values.R), np.ascontiguousarray(values.p),
                                              *geometry_cached(self.robot), rG, Sst, mg, float(floor), s_pen, on, jac,
                                              D, g, valid)
        if jac:
            self.invalid = int((~valid).sum())
        return float(cost)

    def cost(self, values) -> float:
        if available():
            return self._compiled_rows(values, 0.0, False) + self.prior_cost(values)
        res = _statics_residual(self._robot(values), values.R, values.p, jacobians=False, sigmas=self.sigmas)
        r = np.where((res.valid & self.on)[:, None], res.residual, 0.0)
        return 0.5 * float(np.sum(r * r)) + self.prior_cost(values)

    def add_to_chain(self, values, D: np.ndarray, U: np.ndarray, g: np.ndarray, glob=None) -> float:
        """J^T J into each state's pose block, -J^T r into its gradient (with the shared centre of
        mass its columns into ``glob``); returns the cost."""
        shared = glob is not None and self._shares(values)
        if shared:
            self._add_prior(values, glob)
        if available():
            return (self._compiled_rows(values, 0.0 if self.penalty else -np.inf, True, D, g, glob if shared else None)
                    + self.prior_cost(values))
        res = _statics_residual(self._robot(values), values.R, values.p, jacobians=True,
                                tension_floor_n=0.0 if self.penalty else -np.inf, sigmas=self.sigmas)
        ok = res.valid & self.on
        self.invalid = int((~res.valid & self.on).sum())
        r = np.where(ok[:, None], res.residual, 0.0)
        J = np.where(ok[:, None, None], res.jacobian, 0.0)
        D[:, :6, :6] += np.einsum("nri,nrj->nij", J, J)
        g[:, :6] -= np.einsum("nri,nr->ni", J, r)
        if shared:
            Jc = self._com_jacobian(values, ok)[:, :, list(self.com_axes)]
            G = self.n_global
            glob.C[:, :6, :G] += np.einsum("nri,nrj->nij", J, Jc)
            glob.H[:G, :G] += np.einsum("nri,nrj->ij", Jc, Jc)
            glob.g[:G] -= np.einsum("nri,nr->i", Jc, r)
        return 0.5 * float(np.sum(r * r)) + self.prior_cost(values)

    def factors(self, held: bool = False) -> gtsam.NonlinearFactorGraph:
        """One :class:`StaticsFactor` per pose with statics rows; with the offset the rows' own,
        each also on the offset's key (:data:`COM_KEY`), and its prior."""
        g = gtsam.NonlinearFactorGraph()
        own = self.own_prior
        for k in np.flatnonzero(self.on):
            g.add(StaticsFactor(pose_key(int(k)), self.robot,
                                sigmas=None if self.sigmas is None else self.sigmas[k],
                                com_key=COM_KEY if own else None, com_axes=self.com_axes))
        if own:
            g.add(gtsam.PriorFactorVector(COM_KEY, np.zeros(self.n_global),
                                          gtsam.noiseModel.Isotropic.Sigma(self.n_global, self.com_std_m)))
        return g


class PhysicsTerms:
    """The smoother's physics terms (any of :class:`DynamicsTerms`, :class:`StaticsTerms`),
    with their interface: the sum of their costs and blocks."""

    def __init__(self, terms):
        self.terms = [t for t in terms if t is not None]

    def __len__(self) -> int:
        return len(self.terms)

    @property
    def n_global(self) -> int:
        """Global variables the terms share (the centre-of-mass offset: 3; else 0): one set for
        all of them (the statics rows share the dynamics terms' offset)."""
        return max((getattr(t, "n_global", 0) for t in self.terms), default=0)

    def describe(self) -> str:
        return ", ".join(t.describe() for t in self.terms)

    def refresh(self) -> None:
        for t in self.terms:
            t.refresh()

    def set_penalty(self, on: bool) -> None:
        """The negative-tension penalty rows on or off (off: the covariance, an inequality is not
        a measurement)."""
        for t in self.terms:
            t.penalty = bool(on)

    def hold(self, R, p, W) -> None:
        for t in self.terms:
            t.hold(R, p, W)

    def cost(self, values) -> float:
        return sum(t.cost(values) for t in self.terms)

    def add_to_chain(self, values, D, U, g, glob=None) -> float:
        return sum(t.add_to_chain(values, D, U, g, glob) if getattr(t, "n_global", 0) else
                   t.add_to_chain(values, D, U, g) for t in self.terms)

    def factors(self, held: bool = False) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for t in self.terms:
            g.push_back(t.factors(held))
        return g
