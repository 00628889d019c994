"""Marginal covariances of a chain of states at any length (no ``gtsam.Marginals``).

``gtsam.Marginals`` overflows the 8 MiB stack on chains longer than about 85,000 poses
(GTSAM_NOTES). A smoother's linearized problem is a chain: state k (its pose, and its body
twist with the WNOA prior) couples only to state k+1 once the earlier states are eliminated.
Eliminating the linear graph in chain order (x0, v0, x1, v1, ...) gives a Gaussian Bayes net
whose conditionals, grouped per state, read R_k x_k + S_k x_k+1 = d_k (R_k upper triangular,
unit noise). So x_k = R_k^-1 d_k - G_k x_k+1 + e_k with G_k = R_k^-1 S_k and
cov(e_k) = P_k = R_k^-1 R_k^-T, and the marginals follow from the backward (RTS-style)
recursion

    Sigma_N-1 = P_N-1,      Sigma_k = P_k + G_k Sigma_k+1 G_k^T,

a loop of two small matrix products per state, O(N) time, O(chunk) extra memory and no
recursion depth. :func:`block_tridiagonal_covariances` is the same recursion written on the
block-tridiagonal Hessian (forward Schur complements, then backward). Covariances are in the
tangent at the linearization point, [omega, v] per pose (as GTSAM's marginals).
"""

from __future__ import annotations

import gtsam
import numpy as np

__all__ = ["bayes_net_chain_covariances", "block_tridiagonal_covariances"]


def bayes_net_chain_covariances(bn: gtsam.GaussianBayesNet, state_keys: np.ndarray, chunk: int = 20000) -> np.ndarray:
    """Marginal covariances (N, s, s) of the N states of a chain from its Bayes net.

    ``bn``: the result of ``gfg.eliminateSequential(ordering)`` with ``ordering`` the keys of
    ``state_keys`` (N, s/6) row by row (each key a 6-vector: Pose3 or twist), one conditional per
    key. Raises ``ValueError`` if a conditional has a parent outside its own or the next state
    (the graph is not a chain in this order)."""
    keys = np.asarray(state_keys, dtype=np.int64)
    if keys.ndim == 1:
        keys = keys[:, None]
    N, per = keys.shape
    s = 6 * per
    if bn.size() != N * per:
        raise ValueError(f"Bayes net: expected {N * per} conditionals (one per key), got {bn.size()}")
    out = np.empty((N, s, s))
    Sigma_next = None
    for hi in range(N, 0, -chunk):
        lo = max(0, hi - chunk)
        n = hi - lo
        Rb = np.zeros((n, s, s))
        Sb = np.zeros((n, s, s))
        # fast path: the parents of key j of state i are the keys after it in the chain order up
        # to the end of state i + 1 (what eliminating a chain in that order gives); S is then
        # [own keys after j | next state] in order
        R_all = [[] for _ in range(per)]
        fast = [([], []) for _ in range(per)]
        slow = []
        for i in range(lo, hi):
            own = keys[i].tolist()
            nxt = keys[i + 1].tolist() if i + 1 < N else []
            for j in range(per):
                c = bn.at(i * per + j)
                ck = c.keys()
                if ck[0] != own[j]:
                    raise ValueError(f"Bayes net: conditional {i * per + j} is on key {ck[0]}, expected {own[j]}")
                R = c.R()
                if R.shape != (6, 6):
                    raise ValueError("Bayes net: expected one 6-dimensional frontal per conditional")
                R_all[j].append(R)
                if len(ck) == 1:
                    continue
                if ck[1:] == own[j + 1:] + nxt and nxt:
                    fast[j][0].append(i - lo)
                    fast[j][1].append(c.S())
                else:
                    slow.append((i, j, ck, c.S()))
        for j in range(per):
            o = 6 * j
            Rb[:, o:o + 6, o:o + 6] = np.array(R_all[j])
            idx, Ss = fast[j]
            if idx:
                Sj = np.array(Ss)
                w_own = s - o - 6
                Rb[idx, o:o + 6, o + 6:] = Sj[:, :, :w_own]
                Sb[idx, o:o + 6, :] = Sj[:, :, w_own:]
        for i, j, ck, S in slow:
            o = 6 * j
            own = keys[i].tolist()
            nxt = keys[i + 1].tolist() if i + 1 < N else []
            for a, pk in enumerate(ck[1:]):
                if pk in own:
                    off = 6 * own.index(pk)
                    Rb[i - lo, o:o + 6, off:off + 6] = S[:, 6 * a:6 * a + 6]
                elif pk in nxt:
                    off = 6 * nxt.index(pk)
                    Sb[i - lo, o:o + 6, off:off + 6] = S[:, 6 * a:6 * a + 6]
                else:
                    raise ValueError(f"Bayes net: key {ck[0]} has parent {pk} outside the next state")
        Rinv = np.linalg.inv(Rb)
        P = Rinv @ Rinv.transpose(0, 2, 1)
        G = Rinv @ Sb
        del Rb, Sb, Rinv
        for i in range(n - 1, -1, -1):
            if Sigma_next is None:
                Sig = P[i]
            else:
                Gi = G[i]
                Sig = P[i] + Gi @ Sigma_next @ Gi.T
            out[lo + i] = Sig
            Sigma_next = Sig
    return 0.5 * (out + out.transpose(0, 2, 1))


def block_tridiagonal_covariances(D: np.ndarray, B: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """Diagonal blocks (N, s, s) of H^-1 for the SPD block-tridiagonal H with diagonal blocks
    D (N, s, s) and upper blocks B (N-1, s, s) (B_k = H_{k,k+1}).

    Forward: S_0 = D_0, S_k = D_k - B_k-1^T S_k-1^-1 B_k-1; backward: Sigma_N-1 = S_N-1^-1,
    Sigma_k = S_k^-1 + G_k Sigma_k+1 G_k^T with G_k = S_k^-1 B_k. ``overwrite``: reuse D and
    B's memory (both are destroyed). Raises ``np.linalg.LinAlgError`` if H is not positive
    definite."""
    D = np.asarray(D, dtype=float)
    B = np.asarray(B, dtype=float)
    N = D.shape[0]
    if B.shape != (max(N - 1, 0),) + D.shape[1:]:
        raise ValueError(f"B: expected {(max(N - 1, 0),) + D.shape[1:]}, got {B.shape}")
    S = D if overwrite else D.copy()
    G = B if overwrite else B.copy()
    for k in range(1, N):
        X = np.linalg.solve(S[k - 1], G[k - 1])  # S_{k-1}^-1 B_{k-1}
        S[k] -= G[k - 1].T @ X
        G[k - 1] = X
    d = np.diagonal(S, axis1=1, axis2=2)
    if not np.all(np.isfinite(S)) or np.any(d <= 0):
        raise np.linalg.LinAlgError("the chain's Hessian is not positive definite")
    Sig = np.linalg.inv(S)
    for k in range(N - 2, -1, -1):
        Gk = G[k]
        Sig[k] += Gk @ Sig[k + 1] @ Gk.T
    return 0.5 * (Sig + Sig.transpose(0, 2, 1))
