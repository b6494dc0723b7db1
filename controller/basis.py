"""Exponential parametrization of the command sequence (eqs. 22-24)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# The largest condition number of one rotor's basis (columns scaled to unit length) that is
# accepted. Measured (scratch grid over n_e 1-20, alpha 1e-6-100 s, beta 1.001-1000, N = 5, 20,
# 50 at tau_s = 0.05 s, 4 s step flights): every basis below 1e6 built its QP and flew without a
# failed solve or fallback; from 2.7e6 on at N = 50 the QP's Hessian is no longer positive
# definite in double precision (it holds P's conditioning squared).
MAX_CONDITION = 1e6
ALPHA_RANGE = (1e-6, 100.0)  # s: where the allowed alpha interval is looked for
BETA_RANGE = (1.0, 1000.0)  # beta in (1, 1000]


class BasisError(ValueError):
    """The basis is degenerate at this horizon and tau_s; `field` is n_e, alpha or beta."""

    def __init__(self, field: str, message: str):
        super().__init__(f"ExponentialBasis.{field}: {message}")
        self.field, self.detail = field, message


def condition(n_e: int, alpha: float, beta: float, N: int, tau_s: float) -> float:
    """Condition number of one rotor's N x n_e block of P (eq. 22), its columns scaled to unit
    length: large when modes are collinear over the horizon or vanish within one step (then
    they all equal the first move); inf when n_e > N."""
    if n_e > N:
        return np.inf
    lam = -2.0 / (alpha * (np.arange(n_e) * beta + 1.0))  # eq. 23
    E = np.exp(np.arange(N)[:, None] * tau_s * lam[None, :])
    E /= np.linalg.norm(E, axis=0)
    s = np.linalg.svd(E, compute_uv=False)
    with np.errstate(over="ignore", divide="ignore"):
        return float(s[0] / s[-1]) if s[-1] > 0 else np.inf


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
    collinear and the angle peak creeps above 5 deg (docs/explanation/prediction.md, "Choosing beta")."""

    n_e: int | Sequence[int] = 2
    alpha: float | Sequence[float] = 0.1
    beta: float = 2.0

    def __post_init__(self):
        try:
            n_e = np.atleast_1d(np.asarray(self.n_e, dtype=float))
        except (TypeError, ValueError):
            n_e = None
        if (
            n_e is None
            or n_e.ndim != 1
            or n_e.size == 0
            or np.any(~np.isfinite(n_e))
            or np.any(n_e < 1)
            or np.any(n_e != np.round(n_e))
            or isinstance(self.n_e, bool)
        ):
            raise ValueError(f"ExponentialBasis.n_e = {self.n_e!r}: an integer >= 1, or one per rotor")
        try:
            alpha = np.atleast_1d(np.asarray(self.alpha, dtype=float))
        except (TypeError, ValueError):
            alpha = None
        if alpha is None or alpha.ndim != 1 or alpha.size == 0 or np.any(~np.isfinite(alpha)) or np.any(alpha <= 0):
            raise ValueError(f"ExponentialBasis.alpha = {self.alpha!r}: settling time(s) > 0 s, one or one per rotor")
        if n_e.size > 1 and alpha.size > 1 and n_e.size != alpha.size:
            raise ValueError(
                f"ExponentialBasis.alpha has {alpha.size} entries and n_e {n_e.size}: give one "
                "value, or one per rotor for each"
            )
        if (
            isinstance(self.beta, bool)
            or not isinstance(self.beta, (int, float, np.integer, np.floating))
            or not (np.isfinite(self.beta) and self.beta > 1)
        ):
            raise ValueError(f"ExponentialBasis.beta = {self.beta!r} must be a finite number > 1 (eq. 23)")

    def per_input(self, n_u: int) -> tuple[np.ndarray, np.ndarray]:
        """n_e and alpha for each of the n_u inputs; ValueError when a per-rotor list has the wrong length."""
        out = []
        for name, dtype in (("n_e", int), ("alpha", float)):
            v = np.atleast_1d(np.asarray(getattr(self, name), dtype=float)).astype(dtype)
            if v.size not in (1, n_u):
                raise ValueError(
                    f"ExponentialBasis.{name} = {getattr(self, name)!r}: one value or one per "
                    f"input ({n_u} rotors), not {v.size}"
                )
            out.append(np.broadcast_to(v, (n_u,)))
        return out[0], out[1]

    def rates(self, n_u: int) -> list[np.ndarray]:
        """lambda_l^j [1/s] for each rotor j (eq. 23)."""
        n_e, alpha = self.per_input(n_u)
        return [-2.0 / (alpha[j] * (np.arange(n_e[j]) * self.beta + 1.0)) for j in range(n_u)]

    def n_p(self, n_u: int) -> int:
        """Size of the parameter vector p (eq. 24)."""
        return int(np.sum(self.per_input(n_u)[0]))

    def check(self, N: int, tau_s: float, n_u: int = 4) -> None:
        """BasisError naming n_e, alpha or beta, with the range allowed at this horizon N and tau_s,
        when a rotor's modes are collinear or vanish over the horizon (`condition` above
        MAX_CONDITION): the QP's Hessian would not be positive definite, or barely."""
        n_e, alpha = self.per_input(n_u)
        for j in dict.fromkeys(zip(n_e.tolist(), alpha.tolist())):
            _check_rotor(int(j[0]), float(j[1]), float(self.beta), int(N), float(tau_s))

    def matrix(self, N: int, n_u: int, tau_s: float) -> np.ndarray:
        """P (N n_u x n_p) with u~ - u_eq = P p; row block i holds exp(lambda i tau_s) (eq. 22)."""
        i = np.arange(N)[:, None]
        P = np.zeros((N * n_u, self.n_p(n_u)))
        col = 0
        for j, lam in enumerate(self.rates(n_u)):
            P[j::n_u, col : col + lam.size] = np.exp(lam[None, :] * i * tau_s)
            col += lam.size
        return P


def _interval(values: np.ndarray, ok: np.ndarray) -> tuple[float, float] | None:
    """The longest run of consecutive accepted grid values, as (first, last), or None."""
    best, start = None, None
    for i, good in enumerate([*ok.tolist(), False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if best is None or i - start > best[1] - best[0]:
                best = (start, i - 1)
            start = None
    return None if best is None else (float(values[best[0]]), float(values[best[1]]))


@functools.lru_cache(maxsize=256)
def _check_rotor(n_e: int, alpha: float, beta: float, N: int, tau_s: float) -> None:
    """`ExponentialBasis.check` for one rotor's (n_e, alpha), cached (every scenario check asks)."""
    c = condition(n_e, alpha, beta, N, tau_s)
    if c <= MAX_CONDITION:
        return
    at = f"at horizon N = {N} and tau_s = {tau_s:g} s"
    n_ok = [k for k in range(1, min(n_e, N) + 1) if condition(k, alpha, beta, N, tau_s) <= MAX_CONDITION]
    alphas = np.logspace(np.log10(ALPHA_RANGE[0]), np.log10(ALPHA_RANGE[1]), 161)
    a_iv = _interval(alphas, np.array([condition(n_e, a, beta, N, tau_s) <= MAX_CONDITION for a in alphas]))
    betas = np.logspace(np.log10(1.01), np.log10(BETA_RANGE[1]), 101)
    b_iv = _interval(betas, np.array([condition(n_e, alpha, b, N, tau_s) <= MAX_CONDITION for b in betas]))
    others = {
        "n_e": f"n_e in [1, {max(n_ok)}]" if n_ok else None,
        "alpha": f"alpha in [{a_iv[0]:.2g}, {a_iv[1]:.2g}] s" if a_iv else None,
        "beta": f"beta in [{b_iv[0]:.3g}, {b_iv[1]:.3g}]" if b_iv else None,
    }
    fast = np.exp(-2.0 * tau_s / alpha)  # the fastest mode after one step
    if n_e > N:
        field, why = "n_e", f"= {n_e}: more modes per rotor than the horizon has steps (linearly dependent)"
    elif n_e > 1 and fast < 1e-3 and others["alpha"]:
        field, why = (
            "alpha",
            (f"= {alpha:g} s: the fastest modes decay to {fast:.1g} within one step, so they all equal the first move"),
        )
    elif others["alpha"] and not (others["n_e"] and max(n_ok) == n_e):
        field, why = "alpha", f"= {alpha:g} s makes the {n_e} modes nearly collinear"
    elif others["n_e"] and max(n_ok) < n_e:
        field, why = "n_e", f"= {n_e}: the modes are nearly collinear"
    else:
        field, why = "beta", f"= {beta:g} makes the {n_e} modes nearly collinear"
    rest = [v for k, v in others.items() if k != field and v]
    given = ", ".join(
        v
        for k, v in (("n_e", f"n_e = {n_e}"), ("alpha", f"alpha = {alpha:g} s"), ("beta", f"beta = {beta:g}"))
        if k != field
    )
    raise BasisError(
        field,
        f"{why} (basis condition number {c:.2g}, at most {MAX_CONDITION:.0e}); allowed "
        f"{others[field] or 'no value'} {at} with {given}" + (f" (or {'; or '.join(rest)})" if rest else ""),
    )
