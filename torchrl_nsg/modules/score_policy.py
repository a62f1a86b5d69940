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
  and :meth:`log_prob` ``-> [*pop, *rest]``;
* :meth:`sample` ``(observation, generator=None) -> action`` and :meth:`sample_with_score`
  ``-> (action, ψ)``: the per-step entry points of an online runner (docs/design.md, "One
  training loop"), on plain tensors. The defaults here are the slow path (a TensorDict, the
  actor's ``forward``, then :meth:`score`: two passes); a policy overrides them with one pass
  that shares the forward computation between the sample and its score.

The linear policies of finite MDPs (:class:`~torchrl_nsg.modules.SigmoidPolicy`,
:class:`~torchrl_nsg.modules.SoftmaxPolicy`) and the Gaussian MLP policy of the pendulum are
score policies. :class:`~torchrl_nsg.modules.ActorScorePolicy` makes any TorchRL probabilistic
actor one: its ``theta`` is a read-only concatenation of the actor's own parameters, so a loss
puts its direction on them with :meth:`ScorePolicy.loss_actor` and the per-step runner with
:meth:`ScorePolicy.apply_direction_` (both defined here for the flat-θ policies).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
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

    def sample(
        self, observation: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """An action ~ π(·|observation) for ``observation [*batch, *feature_shape]``, as the
        actor writes it (its ``out_keys[0]``, e.g. ``[*batch, 1]`` torques or ``[*batch]``
        action indices).

        Default (the slow path): wraps ``observation`` in a TensorDict under ``in_keys[0]``
        and calls the actor under ``set_interaction_type(RANDOM)`` (always a sample). The
        actor draws from the global torch RNG; with ``generator`` the draws come from
        ``generator``'s stream instead (its state is put in the global RNG of its device for
        the call and read back, the global state restored), the same numbers a fast path
        drawing with ``generator=generator`` gets when it draws as ``forward`` does.
        """
        batch = observation.shape[: observation.ndim - len(self.feature_shape)]
        td = TensorDict({self.in_keys[0]: observation}, batch_size=batch)
        with set_interaction_type(InteractionType.RANDOM), _global_rng_from(generator):
            td = self(td)
        return td.get(self.out_keys[0])

    def sample_with_score(
        self, observation: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(action, ψ = ∇θ ln π(action|observation) [*batch, d])``: :meth:`sample` then
        :meth:`score`. Default (the slow path): two passes over the policy; override with one
        that shares the forward computation."""
        action = self.sample(observation, generator)
        return action, self.score(observation, action)

    def chunk_draws(
        self, n: int, chains: torch.Size, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """The random numbers of ``n`` steps of ``chains`` drawn up front, for the compiled
        chunks of :func:`torchrl_nsg.training.run_online` (``compile=True``), which pass row k
        as the third argument of :meth:`sample_with_score`. Default: uniforms ``[n, *chains]``
        in [0, 1) from ``generator`` (``None``: torch's global RNG), the inverse-CDF draws of the
        finite policies; a policy that samples otherwise overrides it (e.g.
        :class:`~torchrl_nsg.modules.GaussianMLPPolicy`: standard normals)."""
        t = self.theta
        return torch.rand((n, *chains), dtype=t.dtype, device=t.device, generator=generator)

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


@contextmanager
def _global_rng_from(generator: torch.Generator | None) -> Iterator[None]:
    """Within the block the global RNG of ``generator``'s device continues ``generator``'s
    stream; on exit ``generator`` is advanced by what was drawn and the global RNG restored.
    ``None``: the global RNG as it is."""
    if generator is None:
        yield
        return
    device = generator.device
    if device.type == "cpu":
        get_state, set_state = torch.get_rng_state, torch.set_rng_state
    else:
        module = getattr(torch, device.type)

        def get_state() -> torch.Tensor:
            return module.get_rng_state(device)

        def set_state(state: torch.Tensor) -> None:
            module.set_rng_state(state, device)

    saved = get_state()
    set_state(generator.get_state())
    try:
        yield
    finally:
        generator.set_state(get_state())
        set_state(saved)
