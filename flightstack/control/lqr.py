"""Linear-quadratic regulator building blocks: discretisation, DARE, backward Riccati.

All controllers here run at the setpoint rate with a zero-order hold, so the
gains are designed on the exactly discretised model (the setpoint period is not
small against the rate-loop lag, and this keeps the design honest about it).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


def c2d(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation via the block matrix exponential.

    ``A`` (..., n, n) and ``B`` (..., n, m): stacks of models (a time-varying
    model's steps) are discretised in one call.
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, m = B.shape[-2:]
    M = np.zeros(A.shape[:-2] + (n + m, n + m))
    M[..., :n, :n] = A
    M[..., :n, n:] = B
    E = scipy.linalg.expm(M * dt)
    return E[..., :n, :n], E[..., :n, n:]


def dlqr(
    Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Infinite-horizon discrete LQR: gain K (u = -K x) and the DARE solution P."""
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return K, P


def tvlqr(
    As: list[np.ndarray] | np.ndarray,
    Bs: list[np.ndarray] | np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    Qf: np.ndarray,
) -> np.ndarray:
    """Finite-horizon, time-varying discrete LQR by the backward Riccati recursion.

    ``As[k], Bs[k]`` map the deviation from step k to k+1; returns gains
    ``K[k]`` (u_k = -K[k] x_k) for k = 0..N-1, with terminal cost ``Qf``.
    """
    N = len(As)
    n, m = np.asarray(Bs[0]).shape
    K = np.zeros((N, m, n))
    P = np.asarray(Qf, dtype=float)
    for k in range(N - 1, -1, -1):
        A, B = As[k], Bs[k]
        BtP = B.T @ P
        K[k] = np.linalg.solve(R + BtP @ B, BtP @ A)
        P = Q + A.T @ P @ (A - B @ K[k])
        P = 0.5 * (P + P.T)  # keep it symmetric against round-off
    return K


def augment_input_lag(
    A: np.ndarray, B: np.ndarray, taus: list[float] | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Append first-order input lags: the plant sees lagged inputs w, w' = (u - w) / tau.

    Models the vehicle's rate and thrust loops (VehicleConfig.rate_tau,
    thrust_tau). Returns (A_aug, B_aug) of state (x, w) and input u (commands).
    A ``tau`` of 0 must not be passed; the caller drops the augmentation then.
    """
    n, m = B.shape
    taus = np.asarray(taus, dtype=float)
    if taus.shape != (m,) or np.any(taus <= 0):
        raise ValueError(f"need {m} positive lag time constants, got {taus}")
    Aa = np.zeros((n + m, n + m))
    Aa[:n, :n] = A
    Aa[:n, n:] = B
    Aa[n:, n:] = -np.diag(1.0 / taus)
    Ba = np.zeros((n + m, m))
    Ba[n:, :] = np.diag(1.0 / taus)
    return Aa, Ba
