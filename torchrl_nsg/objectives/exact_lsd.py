"""The exact log stationary distribution derivative as an LSD critic's estimate (an oracle).

NSG's model-free estimate (thesis ch. 5.3, Theorem 3) regresses rewards on ψ + ∇̂ln d, with the
LSD ∇θ ln d(s) estimated by LSLSD (ch. 4.2). An ablation that feeds the *exact* ∇ln d of the
current θ where the learned estimate goes separates the LSD's error from the regression's own
sampling error. :class:`ExactLSD` does it by keeping a frozen :class:`LSDCritic`'s Ω at the
exact LSD, so the loss reads it where it reads the learned estimate and nothing else changes.
"""

from __future__ import annotations

from typing import Any

import torch

from torchrl_nsg.exact import log_stationary_derivative, policy_chain, stationary_distribution
from torchrl_nsg.modules.finite_policies import FinitePolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic

__all__ = ["ExactLSD", "exact_lsd", "lsd_relative_error"]


def exact_lsd(
    policy: FinitePolicy, P: torch.Tensor, features: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(∇θ ln d [N, S, d], d [N, S])`` at the policy's current θ on each learner's own MDP
    (``P [N, S, A, S]``, ``features [N, S, n]``): the stationary distribution of the policy's
    chain and its log derivative (eq 4.4), without gradient tracking.

    Examples:
        >>> from torchrl_nsg.envs import three_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> m = three_state()
        >>> L, d = exact_lsd(SigmoidPolicy(2), m.P, m.features)
        >>> tuple(L.shape), [round(x * 35) for x in d.tolist()]  # d(θ = 0) = (16, 11, 8)/35
        ((3, 2), [16, 11, 8])
        >>> bool((d.unsqueeze(-1) * L).sum(0).abs().max() < 1e-12)  # Σ_s d(s)∇ln d(s) = 0
        True
    """
    with torch.no_grad():
        pi, score = policy.table(features)
        d = stationary_distribution(policy_chain(P, pi))
        return log_stationary_derivative(P, pi, score, d), d


def lsd_relative_error(omega: torch.Tensor, policy: FinitePolicy, mdp: Any) -> torch.Tensor:
    """‖L̂ − ∇ln d‖_d / ‖∇ln d‖_d ``[N]`` of an LSD estimate L̂(s) = Ωᵀφ(s) (``omega [N, S, d]``,
    the critic's basis = the policy's features), with ‖L‖²_d = Σ_s d(s)‖L(s)‖² at the current θ
    (the d-weighted norm of F_s = Σ d LLᵀ: tr F_s = ‖L‖²_d); ``mdp`` has ``P [N, S, A, S]`` and
    ``features [N, S, d]`` (a :class:`~torchrl_nsg.envs.FiniteMDP`).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import random_mdp
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> m = random_mdp(3, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
        >>> policy = SigmoidPolicy(3, population_shape=(2,), theta0=m.theta0)
        >>> L, _ = exact_lsd(policy, m.P, m.features)
        >>> omega = torch.linalg.solve(m.features, L)  # Ωᵀφ(s) = ∇ln d(s) exactly
        >>> lsd_relative_error(omega, policy, m).max().item() < 1e-10
        True
        >>> lsd_relative_error(torch.zeros_like(omega), policy, m).tolist()
        [1.0, 1.0]
    """
    L, d = exact_lsd(policy, mdp.P, mdp.features)
    Lh = mdp.features.to(omega.dtype) @ omega
    num = (d * (Lh - L).pow(2).sum(-1)).sum(-1)
    den = (d * L.pow(2).sum(-1)).sum(-1)
    return (num / den.clamp_min(torch.finfo(den.dtype).tiny)).sqrt()


class ExactLSD:
    """Keeps a frozen :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic`'s Ω at the exact LSD
    of the current θ, Ω = Φ⁻¹∇ln d, so that Ωᵀφ(s) = ∇ln d(s) exactly.

    ``features`` Φ ``[N, S, S]`` must be square and invertible and be the critic's basis (the
    random MDPs of ch. 5.5.1 have such features); ``P [N, S, A, S]``. The loss built on the
    critic (``NSGLoss(..., train_critic=False)``) then runs its sampled regression with the
    exact LSD in place of the learned one. Call :meth:`refresh` after every change of θ.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import random_mdp
        >>> from torchrl_nsg.modules import LSDCritic, SigmoidPolicy
        >>> m = random_mdp(4, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
        >>> policy = SigmoidPolicy(4, population_shape=(2,), theta0=m.theta0)
        >>> critic = LSDCritic(4, 4, population_shape=(2,))
        >>> oracle = ExactLSD(critic, policy, m.P, m.features)
        >>> L, _ = exact_lsd(policy, m.P, m.features)
        >>> bool((critic.lsd(m.features) - L).abs().max() < 1e-10)
        True
    """

    def __init__(
        self, critic: LSDCritic, policy: FinitePolicy, P: torch.Tensor, features: torch.Tensor
    ) -> None:
        S, e = features.shape[-2], features.shape[-1]
        if S != e or critic.n_features != e:
            raise ValueError(
                f"critic: the exact LSD needs square features used as the critic's basis, got "
                f"features {tuple(features.shape)} and a critic on {critic.n_features}"
            )
        self.critic, self.policy, self.P, self.features = critic, policy, P, features
        self.refresh()

    @torch.no_grad()
    def refresh(self) -> None:
        """Set Ω := Φ⁻¹∇ln d at the policy's current θ."""
        L, _ = exact_lsd(self.policy, self.P, self.features)
        self.critic.omega.copy_(torch.linalg.solve(self.features, L))
