"""A user's own GTSAM factors in the smoothers' graph (docs/graph.md).

Key scheme (the same in ``smooth`` and ``window``): sample k (row k of the log, 0-based) has
its platform pose ``pose_key(k) = 2 k`` (a ``gtsam.Pose3``, world_T_platform, m) and, with the
WNOA motion prior (the default), its body twist ``twist_key(k) = 2 k + 1`` (a 6-vector
[omega (rad/s), v (m/s)], body frame). There are no calibration variables in these modes (the
calibration step runs before the mode, :mod:`cablepose.pipeline`): a factor on any other key is
refused.

A user factor is any ``gtsam.NonlinearFactor`` on those keys (``CustomFactor``,
``BetweenFactorPose3``, ``PriorFactorPose3``, ``PoseTranslationPrior3D`` ...). The compiled
engines call GTSAM for it at every iteration: ``factor.linearize(values)`` gives the whitened
(and robust-reweighted) blocks (A, b), and A^T A, A^T b go into the block-tridiagonal system
when the factor touches one state or two consecutive ones (:meth:`UserFactors.add_to_chain`);
the cost is ``factor.error(values)``. A factor that couples states further apart makes the
mode fall back to GTSAM's own elimination, and the run says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import gtsam
import numpy as np

from cablepose.errors import OptionError
from cablepose.smoothing.motion import pose_key, twist_key

__all__ = ["UserFactors", "pose_key", "twist_key", "as_factor_list"]


def as_factor_list(extra) -> list:
    """The factors of ``extra``: None, one factor, a ``gtsam.NonlinearFactorGraph`` or an
    iterable of factors."""
    if extra is None:
        return []
    if isinstance(extra, gtsam.NonlinearFactorGraph):
        return [extra.at(i) for i in range(extra.size()) if extra.at(i) is not None]
    if isinstance(extra, gtsam.NonlinearFactor):
        return [extra]
    try:
        items = list(extra)
    except TypeError:
        raise OptionError(f"extra_factors: expected gtsam factors (a NonlinearFactorGraph or a list), got "
                          f"{type(extra).__name__}") from None
    for i, f in enumerate(items):
        if not isinstance(f, gtsam.NonlinearFactor):
            raise OptionError(f"extra_factors[{i}]: expected a gtsam.NonlinearFactor, got {type(f).__name__}")
    return items


@dataclass(frozen=True, eq=False)
class _Entry:
    factor: object
    keys: tuple  # gtsam keys in the factor's order
    states: tuple  # sample index of each key
    offsets: tuple  # 0 (pose) or 6 (twist) of each key in its state's block


class UserFactors:
    """The user's factors of a smoother over samples 0..N-1 (``wnoa``: twist keys exist).

    ``chain``: every factor touches one state or two consecutive ones (it can go into the
    compiled block-tridiagonal system). Raises :class:`~cablepose.errors.OptionError` naming
    the factor and key when a key is not one of the scheme's."""

    def __init__(self, extra, N: int, wnoa: bool):
        self.N, self.wnoa = int(N), bool(wnoa)
        entries = []
        for i, f in enumerate(as_factor_list(extra)):
            keys = tuple(int(k) for k in f.keys())
            if not keys:
                raise OptionError(f"extra_factors[{i}]: the factor has no keys")
            states, offs = [], []
            for key in keys:
                k, r = divmod(key, 2)
                if not 0 <= k < self.N or key < 0:
                    raise OptionError(f"extra_factors[{i}]: key {key} is not a sample's (pose_key(k) = 2k, "
                                      f"twist_key(k) = 2k + 1 for k in 0..{self.N - 1})")
                if r == 1 and not self.wnoa:
                    raise OptionError(f"extra_factors[{i}]: key {key} is a twist key, but the random-walk prior has "
                                      f"no twist states (use the WNOA prior)")
                states.append(k)
                offs.append(6 * r)
            entries.append(_Entry(f, keys, tuple(states), tuple(offs)))
        self.entries = entries
        self.graph = gtsam.NonlinearFactorGraph()
        for e in entries:
            self.graph.add(e.factor)
        self._keys = sorted({k for e in entries for k in e.keys})

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def chain(self) -> bool:
        """Every factor on one state or two consecutive ones."""
        return all(max(e.states) - min(e.states) <= 1 for e in self.entries)

    def describe(self) -> str:
        return f"{len(self)} user factor(s) on {len({s for e in self.entries for s in e.states})} sample(s)"

    # ------------------------------------------------------------------ values
    def values_from_chain(self, values) -> gtsam.Values:
        """A ``gtsam.Values`` with the keys the factors touch, from a
        :class:`cablepose.smoothing.chain.ChainValues` (or the matrices of one)."""
        out = gtsam.Values()
        for key in self._keys:
            k, r = divmod(key, 2)
            if r == 0:
                M = np.eye(4)
                M[:3, :3] = values.R[k]
                M[:3, 3] = values.p[k]
                out.insert(key, gtsam.Pose3(M))
            else:
                out.insert(key, np.array(values.W[k], dtype=float))
        return out

    def error(self, values: gtsam.Values) -> float:
        if not self.entries:
            return 0.0
        try:
            err = float(self.graph.error(values))
        except (RuntimeError, ValueError):
            return float("inf")
        return err if np.isfinite(err) else float("inf")

    # ------------------------------------------------------------------ the chain system
    def add_to_chain(self, values: gtsam.Values, D: np.ndarray, U: np.ndarray, g: np.ndarray) -> float:
        """Add every factor's Gauss-Newton blocks A^T A and A^T b (GTSAM's whitened
        linearization at ``values``) into the block-tridiagonal system (D (N, s, s) diagonal,
        U (N-1, s, s) upper blocks U_k = H_k,k+1, g (N, s) with H delta = g); returns their cost.
        Requires :attr:`chain`."""
        for e in self.entries:
            lf = e.factor.linearize(values)
            A, b = lf.jacobian()
            A = np.asarray(A, dtype=float)
            b = np.asarray(b, dtype=float).ravel()
            lkeys = [int(k) for k in lf.keys()]
            cols, col = {}, 0
            for key in lkeys:
                cols[key] = (col, col + 6)  # every variable of the scheme is 6-dimensional
                col += 6
            if A.shape[1] != col:
                raise OptionError(f"extra factor on keys {lkeys}: its Jacobian has {A.shape[1]} columns, expected "
                                  f"{col} (6 per pose or twist)")
            for ka in lkeys:
                sa, oa = divmod(ka, 2)
                oa *= 6
                Aa = A[:, cols[ka][0]:cols[ka][1]]
                g[sa, oa:oa + 6] += Aa.T @ b
                for kb in lkeys:
                    sb, ob = divmod(kb, 2)
                    ob *= 6
                    Ab = A[:, cols[kb][0]:cols[kb][1]]
                    if sb == sa:
                        D[sa, oa:oa + 6, ob:ob + 6] += Aa.T @ Ab
                    elif sb == sa + 1:
                        U[sa, oa:oa + 6, ob:ob + 6] += Aa.T @ Ab
        return self.error(values)

    # ------------------------------------------------------------------ the window's chain
    def normal_blocks(self, factors, values: gtsam.Values, slots: dict, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(A^T A (size, size), A^T b (size,)) of ``factors`` linearized by GTSAM at ``values``
        (whitened, robust-reweighted), each key's 6 columns placed at ``slots[sample] + 0`` (pose)
        or ``+ 6`` (twist): the blocks the window's compiled engine adds to one state's system
        (``slots`` {k: 0}) or to one interval's (``{k - 1: 0, k: s}``)."""
        H = np.zeros((size, size))
        g = np.zeros(size)
        for f in factors:
            lf = f.linearize(values)
            A, b = lf.jacobian()
            A = np.asarray(A, dtype=float)
            b = np.asarray(b, dtype=float).ravel()
            lkeys = [int(k) for k in lf.keys()]
            if A.shape[1] != 6 * len(lkeys):
                raise OptionError(f"extra factor on keys {lkeys}: its Jacobian has {A.shape[1]} columns, expected "
                                  f"{6 * len(lkeys)} (6 per pose or twist)")
            Af = np.zeros((A.shape[0], size))
            for c, key in enumerate(lkeys):
                k, r = divmod(key, 2)
                o = slots[k] + 6 * r
                Af[:, o:o + 6] += A[:, 6 * c:6 * c + 6]
            H += Af.T @ Af
            g += Af.T @ b
        return H, g

    @cached_property
    def by_state(self) -> dict:
        """{sample k: [factors on the pose and/or twist of sample k only]}."""
        out: dict = {}
        for e in self.entries:
            if len(set(e.states)) == 1:
                out.setdefault(e.states[0], []).append(e.factor)
        return out

    @cached_property
    def by_interval(self) -> dict:
        """{sample k: [factors on samples k - 1 and k]} (two consecutive states)."""
        out: dict = {}
        for e in self.entries:
            if len(set(e.states)) == 2 and max(e.states) - min(e.states) == 1:
                out.setdefault(max(e.states), []).append(e.factor)
        return out

    @cached_property
    def general(self) -> list:
        """The entries on samples further apart than consecutive ones."""
        return [e for e in self.entries if max(e.states) - min(e.states) > 1]

    def last_state(self, i: int) -> int:
        """The newest sample factor ``i`` touches (it can join a streaming graph then)."""
        return max(self.entries[i].states)
