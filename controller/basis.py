"""Exponential parametrization of the command sequence (eqs. 22-24)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class ExponentialBasis:
    """u_j(k+i) = u_eq_j + sum_l exp(lambda_l^j i tau_s) p_l^j (eq. 22), i = 0 .. N-1, with
    lambda_l^j = -2 / (alpha_j ((l - 1) beta + 1)) (eq. 23).

    The basis starts at i = 0, so the first applied move is sum_l p_l and is free (the
    paper's eq. 22 leaves the starting index open). It parametrizes the deviation from the
    hover command, so every mode decays back to hover, not to a stopped rotor.

    n_e: exponentials per rotor (int, or one per rotor); alpha: settling time(s) [s];
    beta > 1 spreads the modes: mode l is ((l-1) beta + 1) times slower than the first.
    The default beta = 2 was chosen by a sweep on the paper scenario: the closed-loop tracking
    cost (Q_y-weighted ISE) rises monotonically with beta (74,742 at 2, 78,594 at 10, 79,924 at
    30; x overshoot 1.07 m to 2.22 m); below 2 the gain is under 0.5 % while the two modes turn
    collinear and the angle peak creeps above 5 deg (README, "Choosing beta")."""

    n_e: int | Sequence[int] = 2
    alpha: float | Sequence[float] = 0.1
    beta: float = 2.0

    def __post_init__(self):
        try:
            n_e = np.atleast_1d(np.asarray(self.n_e, dtype=float))
        except (TypeError, ValueError):
            n_e = None
        if n_e is None or n_e.ndim != 1 or n_e.size == 0 or np.any(~np.isfinite(n_e)) or np.any(n_e < 1) \
                or np.any(n_e != np.round(n_e)) or isinstance(self.n_e, bool):
            raise ValueError(f"ExponentialBasis.n_e = {self.n_e!r}: an integer >= 1, or one per rotor")
        try:
            alpha = np.atleast_1d(np.asarray(self.alpha, dtype=float))
        except (TypeError, ValueError):
            alpha = None
        if alpha is None or alpha.ndim != 1 or alpha.size == 0 or np.any(~np.isfinite(alpha)) or np.any(alpha <= 0):
            raise ValueError(f"ExponentialBasis.alpha = {self.alpha!r}: settling time(s) > 0 s, one or one per rotor")
        if n_e.size > 1 and alpha.size > 1 and n_e.size != alpha.size:
            raise ValueError(f"ExponentialBasis.alpha has {alpha.size} entries and n_e {n_e.size}: give one "
                             "value, or one per rotor for each")
        if isinstance(self.beta, bool) or not isinstance(self.beta, (int, float, np.integer, np.floating)) \
                or not (np.isfinite(self.beta) and self.beta > 1):
            raise ValueError(f"ExponentialBasis.beta = {self.beta!r} must be a finite number > 1 (eq. 23)")

    def per_input(self, n_u: int) -> tuple[np.ndarray, np.ndarray]:
        """n_e and alpha for each of the n_u inputs; ValueError when a per-rotor list has the wrong length."""
        out = []
        for name, dtype in (("n_e", int), ("alpha", float)):
            v = np.atleast_1d(np.asarray(getattr(self, name), dtype=float)).astype(dtype)
            if v.size not in (1, n_u):
                raise ValueError(f"ExponentialBasis.{name} = {getattr(self, name)!r}: one value or one per "
                                 f"input ({n_u} rotors), not {v.size}")
            out.append(np.broadcast_to(v, (n_u,)))
        return out[0], out[1]

    def rates(self, n_u: int) -> list[np.ndarray]:
        """lambda_l^j [1/s] for each rotor j (eq. 23)."""
        n_e, alpha = self.per_input(n_u)
        return [-2.0 / (alpha[j] * (np.arange(n_e[j]) * self.beta + 1.0)) for j in range(n_u)]

    def n_p(self, n_u: int) -> int:
        """Size of the parameter vector p (eq. 24)."""
        return int(np.sum(self.per_input(n_u)[0]))

    def matrix(self, N: int, n_u: int, tau_s: float) -> np.ndarray:
        """P (N n_u x n_p) with u~ - u_eq = P p; row block i holds exp(lambda i tau_s) (eq. 22)."""
        i = np.arange(N)[:, None]
        P = np.zeros((N * n_u, self.n_p(n_u)))
        col = 0
        for j, lam in enumerate(self.rates(n_u)):
            P[j::n_u, col:col + lam.size] = np.exp(lam[None, :] * i * tau_s)
            col += lam.size
        return P
