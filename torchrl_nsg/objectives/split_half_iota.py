"""A split-half reliability criterion that sets NSG's ι per learner (beyond the thesis).

Thesis ch. 4.5 interpolates the metric G_ι = F̄_a + ιF_s between Kakade's (ι = 0) and the
state–action Fisher matrix of NSG (ι = 1) and leaves ι a constant. With a learned LSD, F_s is
only as good as the estimate ∇̂ln d; :class:`SplitHalfIota` measures that reliability from the
critics' own statistics and hands ι to :meth:`~torchrl_nsg.objectives.nsg.NSGLoss.set_iota`.

Two extra LSLSD(0) critics (the basis and constants of the loss's own critic, forgetting β² per
own transition so that both cover the main critic's window) are fed alternate blocks of
``block`` transitions. Every ``every`` steps, with W = Σ x xᵀ the loss's forgotten state-feature
moments (its window's visitation) and Ω_A, Ω_B the halves' estimates,

    D = tr(ΔᵀWΔ) / (tr(Ω_AᵀWΩ_A) + tr(Ω_BᵀWΩ_B)),    Δ = Ω_A − Ω_B,

estimates the noise fraction σ²/(s² + σ²) of one half (independent halves with signal energy s²
and noise σ² each); the full-window estimate, with half the noise, gets the reliability
ι = s²/(s² + σ²/2) = 2(1 − D)/(2 − D) ∈ [0, 1] (D clipped to [0, 1]; ι = 0 before both halves
have data). No exact quantity enters.
"""

from __future__ import annotations

import torch

from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.objectives.nsg import NSGLoss

__all__ = ["SplitHalfIota"]


class SplitHalfIota:
    """ι per learner ``[*pop]`` from the disagreement of two half-window LSD critics (module
    docstring); call :meth:`on_step` after every transition (the per-step runner's ``on_step``).

    Args:
        loss: a least-squares :class:`~torchrl_nsg.objectives.nsg.NSGLoss`; its ι is set to 0
            at once and to the criterion's value every ``every`` steps.
        block: transitions per block; blocks alternate between the two halves.
        every: steps between two recomputations of ι.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, torus
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.training import run_online
        >>> m = torus(3, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
        >>> policy = SigmoidPolicy(m.n_features, population_shape=(2,), theta0=m.theta0)
        >>> loss = NSGLoss(policy, baseline="b")
        >>> rule = SplitHalfIota(loss, block=20)
        >>> _ = torch.manual_seed(0)
        >>> env = FiniteMDPEnv.from_mdp(m, seed=0)
        >>> _ = run_online(env, loss, steps=400, lr=0.0, on_step=rule.on_step)
        >>> tuple(rule.iota.shape), bool(((rule.iota > 0) & (rule.iota <= 1)).all())
        ((2,), True)
    """

    def __init__(self, loss: NSGLoss, block: int, every: int = 10) -> None:
        critic = loss.lsd_critic
        e, d, pop = critic.n_features, critic.n_params, critic.population_shape
        self.loss, self.block, self.every = loss, block, every
        self.halves = [
            LSDCritic(
                e,
                d,
                beta=critic.beta**2,
                population_shape=pop,
                recursive=False,
                dtype=critic.A.dtype,
            )
            for _ in range(2)
        ]
        self.iota = torch.zeros(loss.actor_network.population_shape, dtype=critic.A.dtype)
        self.disagreement = torch.ones_like(self.iota)
        loss.set_iota(self.iota)

    @torch.no_grad()
    def on_step(self, t: int, transition) -> None:
        """Feed step ``t``'s transition (``observation``, ``next_observation``, ``score``) to
        its half; recompute ι every ``every`` steps."""
        dt = self.iota.dtype
        half = self.halves[(t // self.block) % 2]
        half.step(
            transition.observation.to(dt), transition.next_observation.to(dt),
            transition.score.to(dt),
        )  # fmt: skip
        if (t + 1) % self.every == 0:
            self.update()

    @torch.no_grad()
    def update(self) -> torch.Tensor:
        """Recompute D and ι from the current statistics; returns ι ``[*pop]``."""
        loss = self.loss
        d, e = loss.w.shape[-1], loss.lsd_critic.n_features
        W = loss.M[..., d : d + e, d : d + e]  # Σ x xᵀ [*pop, e, e]
        oa, ob = (h.estimate() for h in self.halves)

        def energy(om: torch.Tensor) -> torch.Tensor:
            return torch.einsum("...ij,...ik,...kj->...", om, W, om)

        num, den = energy(oa - ob), energy(oa) + energy(ob)
        have = (den > 0) & (self.halves[0].n > 0) & (self.halves[1].n > 0)
        D = torch.where(have, num / den.clamp_min(torch.finfo(den.dtype).tiny), 1.0)
        D = D.clamp(0.0, 1.0)
        self.disagreement = D
        self.iota = 2.0 * (1.0 - D) / (2.0 - D)
        loss.set_iota(self.iota)
        return self.iota
