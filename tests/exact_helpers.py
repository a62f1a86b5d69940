"""Plain helpers shared by the test modules: finite differences, the sigmoid policy written out by
hand, seeded random-MDP cases and the registry of observed finite-difference errors."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import torch

from torchrl_nsg.envs.generators import random_mdp

DTYPE = torch.float64

#: Step of the five-point central difference. Its truncation error is h⁴·f⁽⁵⁾/30 ≈ 3e-14·f⁽⁵⁾ and
#: its rounding error about 1.5·ε_mach·|f|/h ≈ 3e-13·|f|, so FD derivatives of the smooth functions
#: below (logits of order 1–10) are good to ~1e-11 relative (observed: < 2e-11).
FD_STEP = 1e-3

#: Tolerance for "analytic vs five-point FD", relative to the max-norm of the FD reference: three
#: orders of magnitude above the FD error budget of :data:`FD_STEP`, far below any real bug (a
#: wrong term changes the result at O(1)).
FD_RTOL = 1e-8

#: Largest relative FD error seen per quantity (reported in the terminal summary).
FD_ERRORS: dict[str, float] = {}


def record_fd(quantity: str, err: float) -> float:
    FD_ERRORS[quantity] = max(FD_ERRORS.get(quantity, 0.0), err)
    return err


def fd_jacobian(
    f: Callable[[torch.Tensor], torch.Tensor], theta: torch.Tensor, h: float = FD_STEP
) -> torch.Tensor:
    """Five-point central-difference Jacobian of ``f`` at ``theta[n]``: ``[*f(theta).shape, n]``."""
    theta = theta.detach()
    cols = []
    with torch.no_grad():
        for k in range(theta.shape[-1]):
            e = torch.zeros_like(theta)
            e[k] = h
            cols.append(
                (f(theta - 2 * e) - 8 * f(theta - e) + 8 * f(theta + e) - f(theta + 2 * e))
                / (12 * h)
            )
    return torch.stack(cols, -1)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Max-norm error of ``a`` relative to the max-norm of the reference ``b``."""
    a, b = a.detach(), b.detach()
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-300)).item()


def sigmoid_pi(features: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """π(a₀|s) = σ(θᵀφ(s)), π(a₁|s) = σ(−θᵀφ(s)) -> ``[..., S, 2]`` (written out here so that the
    exact-layer tests do not depend on :mod:`torchrl_nsg.modules`)."""
    u = features @ theta.unsqueeze(-1)
    return torch.cat([torch.sigmoid(u), torch.sigmoid(-u)], -1)


def sigmoid_score(features: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """ψ(s, a) = ∇θ ln π(a|s) -> ``[..., S, 2, n]``: π₁φ and −π₀φ (π₁ = σ(−u), not 1 − π₀)."""
    u = (features @ theta.unsqueeze(-1)).unsqueeze(-1)  # [..., S, 1, 1]
    return torch.cat([torch.sigmoid(-u), -torch.sigmoid(u)], -2) * features.unsqueeze(-2)


@dataclass
class Case:
    """One finite MDP with a sigmoid policy at ``theta``."""

    name: str
    P: torch.Tensor
    R: torch.Tensor
    features: torch.Tensor
    theta: torch.Tensor

    @property
    def n_states(self) -> int:
        return self.P.shape[-1]

    def pi(self, theta: torch.Tensor | None = None) -> torch.Tensor:
        return sigmoid_pi(self.features, self.theta if theta is None else theta)

    def score(self, theta: torch.Tensor | None = None) -> torch.Tensor:
        return sigmoid_score(self.features, self.theta if theta is None else theta)


@functools.cache
def make_case(n_states: int, seed: int, theta: str = "theta0") -> Case:
    """``random_mdp(n_states)`` from ``seed``; ``theta`` is the generator's θ0 ~ N(0, 1) or, for
    ``"random"``, a fresh θ ~ N(0, 0.7²) from a second stream (another per-MDP policy).

    Cached (normalizing a 20-state MDP runs policy iteration): tests must not modify the tensors.
    """
    gen = torch.Generator().manual_seed(seed)
    mdp = random_mdp(n_states, generator=gen)
    th = mdp.theta0
    if theta == "random":
        g2 = torch.Generator().manual_seed(1000 + seed)
        th = 0.7 * torch.randn(n_states, generator=g2, dtype=DTYPE)
    return Case(f"S{n_states}-seed{seed}-{theta}", mdp.P, mdp.R, mdp.features, th)


def case_id(params: tuple) -> str:
    return f"S{params[0]}-seed{params[1]}-{params[2]}"


#: (n_states, seed, θ) of the random-MDP cases; the 20-state ones only where they are cheap.
SMALL_CASES = [(3, 0, "theta0"), (3, 1, "random"), (7, 2, "theta0"), (7, 3, "random")]
LARGE_CASES = [(20, 4, "theta0"), (20, 5, "random")]
ALL_CASES = SMALL_CASES + LARGE_CASES


def mp_logit_reference(P: torch.Tensor, R: torch.Tensor, u: torch.Tensor, dps: int = 50):
    """High-precision (mpmath, ``dps`` digits) reference for a two-action sigmoid policy with
    logits ``u[S]`` (π(a₀|s) = σ(u_s)) in logit coordinates: returns float64 tensors
    ``(d[S], grad_u[S], nsg_u[S], kakade_u[S])``. The float64 rows of ``P`` are renormalized in
    high precision first (their sums differ from 1 by rounding)."""
    import mpmath as mp

    with mp.workdps(dps):
        S = P.shape[-1]
        Pm = [[[mp.mpf(float(x)) for x in P[s, a]] for a in range(2)] for s in range(S)]
        Pm = [[[x / mp.fsum(row) for x in row] for row in rows] for rows in Pm]
        rbar = [
            [mp.fsum(Pm[s][a][t] * mp.mpf(float(R[s, a, t])) for t in range(S)) for a in range(2)]
            for s in range(S)
        ]
        p0 = [1 / (1 + mp.exp(-mp.mpf(float(u[s])))) for s in range(S)]
        pi = [[p0[s], 1 - p0[s]] for s in range(S)]
        c = [[pi[s][1], -pi[s][0]] for s in range(S)]  # ∂ ln π(a|s) / ∂u_s
        P_pi = mp.matrix(S, S)
        for s in range(S):
            for t in range(S):
                P_pi[s, t] = pi[s][0] * Pm[s][0][t] + pi[s][1] * Pm[s][1][t]
        d = mp.lu_solve((mp.eye(S) - P_pi + mp.ones(S, S)).T, mp.ones(S, 1))
        Z = mp.inverse(mp.eye(S) - P_pi + mp.ones(S, 1) * d.T)  # fundamental matrix
        L = mp.matrix(S, S)  # L[s, k] = ∂ ln d(s) / ∂u_k = (dᵀ ∂P_π/∂u_k Z)_s / d(s)
        for k in range(S):
            dP = mp.matrix(S, S)
            for t in range(S):
                dP[k, t] = mp.fsum(pi[k][a] * c[k][a] * Pm[k][a][t] for a in range(2))
            dd = d.T * dP * Z
            for s in range(S):
                L[s, k] = dd[0, s] / d[s]
        F = mp.matrix(S, S)  # F_sa = Σ dπ φφᵀ, φ = ∇ln(dπ)
        g = mp.matrix(S, 1)  # eq 2.8
        F_a = mp.matrix(S, S)
        for s in range(S):
            for a in range(2):
                wgt = d[s] * pi[s][a]
                phi = [(c[s][a] if k == s else 0) + L[s, k] for k in range(S)]
                for k in range(S):
                    g[k] += wgt * phi[k] * rbar[s][a]
                    for j in range(S):
                        F[k, j] += wgt * phi[k] * phi[j]
            F_a[s, s] = d[s] * pi[s][0] * pi[s][1]
        nsg = mp.lu_solve(F, g)
        kakade = mp.lu_solve(F_a, g)

        def to_torch(v):
            return torch.tensor([float(x) for x in v], dtype=DTYPE)

        return to_torch(d), to_torch(g), to_torch(nsg), to_torch(kakade)


def logit_score(pi: torch.Tensor) -> torch.Tensor:
    """Score of the sigmoid policy in logit coordinates u = Φθ: ψ_u(s, a) = c(s, a)·e_s with
    c(s, a₀) = π(a₁|s), c(s, a₁) = −π(a₀|s) -> ``[..., S, 2, S]``."""
    S = pi.shape[-2]
    coef = torch.stack([pi[..., 1], -pi[..., 0]], -1)
    return coef.unsqueeze(-1) * torch.eye(S, dtype=pi.dtype).unsqueeze(-2)
