"""The interface every policy of the score-based losses provides.

The losses of :mod:`torchrl_nsg.objectives` (NTD, extended NTD, NAC, Kimura's actor-critic,
GPOMDP, Konda's actor-critic, LSLSD-PG) need only the score ψ = ∇θ ln π(a|s) of the taken
action and a flat parameter vector θ on which ``loss_actor = −Σ θ·direction`` puts the estimated
direction. A :class:`ScorePolicy` is a TorchRL actor (``TensorDictModuleBase``: reads
``observation``, writes ``action`` and ``action_log_prob``) with

* ``theta``: one ``nn.Parameter`` ``[*population, d]`` holding *all* policy parameters (a
  network's weights are views into it), so one optimizer step applies a direction to them all;
* ``population_shape``: the leading dims of independent learners (``()`` for one learner);
* ``n_params``: d;
* ``feature_shape``: the trailing shape of the observation the policy reads;
* :meth:`score` ``(observation [*pop, *rest, *feature_shape], action) -> ψ [*pop, *rest, d]``
  and :meth:`log_prob` ``-> [*pop, *rest]``.

The linear policies of finite MDPs (:class:`~torchrl_nsg.modules.SigmoidPolicy`,
:class:`~torchrl_nsg.modules.SoftmaxPolicy`) and the Gaussian MLP policy of the pendulum are
score policies. :class:`~torchrl_nsg.modules.ActorScorePolicy` makes any TorchRL probabilistic
actor one: its ``theta`` is a read-only concatenation of the actor's own parameters, so a loss
puts its direction on them with :meth:`ScorePolicy.loss_actor` and the per-step runner with
:meth:`ScorePolicy.apply_direction_` (both defined here for the flat-θ policies).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["ScorePolicy"]


class ScorePolicy(TensorDictModuleBase):
    """Base class of policies with a flat parameter ``theta [*population, d]`` and a score."""

    theta: nn.Parameter
    population_shape: torch.Size
    feature_shape: tuple[int, ...]

    @property
    def n_params(self) -> int:
        """d, the length of θ (and of ψ)."""
        return int(self.theta.shape[-1])

    def score(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ψ = ∇θ ln π(a|s) ``[*batch, d]`` for ``observation [*batch, *feature_shape]``."""
        raise NotImplementedError

    def log_prob(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """ln π(a|s) ``[*batch]``."""
        raise NotImplementedError

    def loss_actor(self, direction: torch.Tensor) -> torch.Tensor:
        """−Σ θ·direction with ``direction [*population, d]`` detached: its gradient is
        −direction, so ``torch.optim.SGD(policy.parameters(), lr=α)`` performs
        θ := θ + α·direction (docs/design.md, *Loss convention*)."""
        return -(self.theta * direction.detach()).sum()

    def apply_direction_(self, direction: torch.Tensor, lr: float | torch.Tensor) -> None:
        """θ += lr·direction in place, without autograd (the per-step runner's update).
        ``direction [*population, d]`` (zero a diverged learner's entries first); ``lr`` a number
        or one per learner ``[*population]``."""
        theta = self.theta
        with torch.no_grad():
            if isinstance(lr, torch.Tensor) and lr.ndim > 0:
                theta.addcmul_(lr.reshape((*lr.shape, *([1] * (theta.ndim - lr.ndim)))), direction)
            else:
                theta.add_(direction, alpha=float(lr))
