"""Extreme average rewards over all policies of a finite MDP.

``sup_θ R(θ)`` over stationary stochastic policies is attained (in the limit) by deterministic
policies; with several recurrent classes under a deterministic policy the supremum is the best
class's gain, i.e. ``max_s g*(s)`` of the optimal multichain gain vector. It is computed exactly by
Howard's multichain policy iteration (Puterman 1994, §9.2: gain improvement first, then bias), or
by enumerating all ``A^S`` deterministic policies for small MDPs; the two agree (tested).
"""

from __future__ import annotations

import itertools

import torch

from torchrl_nsg._validation import checked
from torchrl_nsg.exact import _checks
from torchrl_nsg.exact.analysis import expected_reward
from torchrl_nsg.exact.markov import limiting_matrix

__all__ = ["deterministic_gains", "optimal_gain", "reward_range"]

#: Largest |S| for which :func:`reward_range` enumerates deterministic policies by default.
ENUMERATE_MAX_STATES = 6


def _policy_tensors(P: torch.Tensor, rbar: torch.Tensor, actions: torch.Tensor):
    """``actions[..., S]`` (long) -> ``P_mu[..., S, S]``, ``r_mu[..., S]``."""
    idx = actions.unsqueeze(-1)
    r_mu = torch.gather(rbar, -1, idx).squeeze(-1)
    S = P.shape[-1]
    P_mu = torch.gather(P, -2, idx.unsqueeze(-1).expand(*actions.shape, 1, S)).squeeze(-2)
    return P_mu, r_mu


@checked(_checks.check_deterministic_gains_args)
def deterministic_gains(P: torch.Tensor, R: torch.Tensor, actions: torch.Tensor):
    """Gain ``g[..., S]`` and bias ``h[..., S]`` of deterministic policies ``actions[..., S]``.

    ``g = P* r_μ`` (P* the Cesàro limit), ``h = (I - P_μ + P*)⁻¹ (I - P*) r_μ``.
    """
    rbar = expected_reward(P, R)
    batch = torch.broadcast_shapes(rbar.shape[:-2], actions.shape[:-1])
    S, A = rbar.shape[-2:]
    P = P.expand(*batch, S, A, S)
    rbar = rbar.expand(*batch, S, A)
    P_mu, r_mu = _policy_tensors(P, rbar, actions.expand(*batch, S))
    P_star = limiting_matrix(P_mu)
    g = torch.einsum("...st,...t->...s", P_star, r_mu)
    eye = torch.eye(S, dtype=P.dtype, device=P.device)
    rhs = r_mu - g
    h = torch.linalg.solve(eye - P_mu + P_star, rhs.unsqueeze(-1)).squeeze(-1)
    return g, h


@checked(_checks.check_optimal_gain_args)
def optimal_gain(P: torch.Tensor, R: torch.Tensor, max_iter: int = 200, tol: float = 1e-11):
    """Optimal gain vector ``g*[..., S]`` and an optimal deterministic policy ``[..., S]`` by
    multichain policy iteration, batched over MDPs (each stops when its policy is stable)."""
    rbar = expected_reward(P, R)
    batch, (S, A) = rbar.shape[:-2], rbar.shape[-2:]
    P = P.expand(*batch, S, A, S)
    scale = rbar.abs().amax(dim=(-1, -2), keepdim=True).clamp_min(1e-300).squeeze(-1)  # [..., 1]
    mu = rbar.argmax(-1)
    for _ in range(max_iter):
        g, h = deterministic_gains(P, R, mu)
        Gq = torch.einsum("...sat,...t->...sa", P, g)
        cur_G = torch.gather(Gq, -1, mu.unsqueeze(-1)).squeeze(-1)
        best_G, arg_G = Gq.max(-1)
        gain_switch = best_G > cur_G + tol * scale
        new_mu = torch.where(gain_switch, arg_G, mu)
        # bias improvement only where no state of that MDP improved its gain
        no_gain_change = ~gain_switch.any(-1, keepdim=True)
        Hq = rbar + torch.einsum("...sat,...t->...sa", P, h)
        Hq = torch.where(Gq >= best_G.unsqueeze(-1) - tol * scale.unsqueeze(-1), Hq, -torch.inf)
        cur_H = torch.gather(Hq, -1, mu.unsqueeze(-1)).squeeze(-1)
        best_H, arg_H = Hq.max(-1)
        bias_switch = no_gain_change & (best_H > cur_H + tol * scale)
        new_mu = torch.where(bias_switch, arg_H, new_mu)
        if bool((new_mu == mu).all()):
            return g, mu
        mu = new_mu
    raise RuntimeError(f"optimal_gain: policy iteration did not converge in {max_iter} iterations")


def _enumerate_extremes(P: torch.Tensor, R: torch.Tensor):
    S, A = P.shape[-3], P.shape[-2]
    pols = torch.tensor(list(itertools.product(range(A), repeat=S)), device=P.device)  # [K, S]
    Pk = P.unsqueeze(-4)  # [..., 1, S, A, S]
    Rk = R.unsqueeze(-4)
    g, _ = deterministic_gains(Pk, Rk, pols)  # [..., K, S]
    return g.amin(dim=(-1, -2)), g.amax(dim=(-1, -2))


@checked(_checks.check_reward_range_args)
def reward_range(
    P: torch.Tensor, R: torch.Tensor, method: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(inf_θ R(θ), sup_θ R(θ))`` over all stationary policies, each ``[...]``.

    Args:
        method: ``"enumerate"`` (all A^S deterministic policies), ``"policy_iteration"`` or
            ``"auto"`` (enumerate when |S| <= 6).
    """
    if method not in ("auto", "enumerate", "policy_iteration"):
        raise ValueError(
            f"method: must be 'auto', 'enumerate' or 'policy_iteration', got {method!r}"
        )
    S = P.shape[-3]
    if method == "enumerate" or (method == "auto" and S <= ENUMERATE_MAX_STATES):
        return _enumerate_extremes(P, R)
    g_max, _ = optimal_gain(P, R)
    g_min, _ = optimal_gain(P, -R)
    return -g_min.amax(-1), g_max.amax(-1)
