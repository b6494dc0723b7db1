"""Condensed prediction matrices: xi(k+1..k+N) = Phi xi(k) + Psi u~ (eqs. 3-5)."""

from __future__ import annotations

import numpy as np


def prediction_matrices(A: np.ndarray, B: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Phi (N n x n) stacks A^1..A^N (eq. 4); Psi (N n x N m) is block lower triangular with
    block (i, j) = A^(i-j) B for j <= i (eq. 5). Built by recursion, once, not from the
    selection operators Pi of the paper."""
    A, B = np.asarray(A, float), np.asarray(B, float)
    n, m = B.shape
    if A.shape != (n, n):
        raise ValueError(f"A has shape {A.shape}, expected ({n}, {n}) to match B {B.shape}")
    if not (isinstance(N, (int, np.integer)) and N >= 1):
        raise ValueError(f"horizon N = {N!r} must be an integer >= 1")
    Phi = np.empty((N * n, n))
    AkB = np.empty((N * n, m))  # [B; AB; ...; A^(N-1) B]
    Ak, AkBi = A.copy(), B.copy()
    for i in range(N):  # constant matrices: built once, before the loop runs
        Phi[i * n : (i + 1) * n] = Ak
        AkB[i * n : (i + 1) * n] = AkBi
        Ak = A @ Ak
        AkBi = A @ AkBi
    Psi = np.zeros((N * n, N * m))
    for j in range(N):  # column block j is the first column block shifted down by j blocks
        Psi[j * n :, j * m : (j + 1) * m] = AkB[: (N - j) * n]
    return Phi, Psi
