"""A loss wrapper that adds recorded quantities to a loss's outputs (TorchRL face).

:func:`~torchrl_nsg.training.train_online` records the keys it is given from the loss's output
tensordict. A quantity that the loss does not compute itself, such as the exact average reward
R(θ) (eq 2.1) of each learner's own finite MDP at the θ the update sees, is added by wrapping
the loss in :class:`RecordingLoss`; an optional ``after_step`` hook runs after each optimizer
step (train_online calls ``after_step`` when the module has one), e.g. to project θ.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase

__all__ = ["RecordingLoss"]


class RecordingLoss(torch.nn.Module):
    """``loss`` whose output gains ``{key: fn()}`` for every entry of ``record`` on every
    ``every``-th call (calls 0, every, 2·every, ...; evaluated after the loss, at the θ the call
    sees, before that call's optimizer step); ``after_step`` (no arguments) runs after each
    optimizer step of :func:`~torchrl_nsg.training.train_online`.

    Examples:
        >>> import torch
        >>> from torchrl_nsg import envs, exact, modules, objectives, training
        >>> m = envs.kakade_two_state()
        >>> policy = modules.SigmoidPolicy(2, population_shape=(2,), theta0=m.theta0)
        >>> def reward():
        ...     return exact.average_reward(m.P, m.R, policy.table(m.features)[0]).detach()
        >>> ntd = objectives.NTDLoss(policy, gamma=0.9)
        >>> loss = RecordingLoss(ntd, {"average_reward": reward}, every=5)
        >>> env = envs.FiniteMDPEnv.from_mdp(m, batch_size=(2,), seed=0)
        >>> data = iter(lambda: env.rollout(1, policy), None)  # slices [2, 1]
        >>> sgd = torch.optim.SGD(policy.parameters(), lr=0.1)
        >>> out = training.train_online(
        ...     loss, sgd, steps=10, data=data, record=("average_reward",), record_every=5
        ... )
        >>> out["step"].tolist(), tuple(out["average_reward"].shape)
        ([0, 5], (2, 2))
    """

    def __init__(
        self,
        loss: torch.nn.Module,
        record: Mapping[str, Callable[[], torch.Tensor]],
        every: int = 1,
        after_step: Callable[[], None] | None = None,
    ) -> None:
        super().__init__()
        self.loss, self.record, self.every, self.hook = loss, dict(record), every, after_step
        self.calls = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        out = self.loss(td)
        if self.calls % self.every == 0:
            for key, fn in self.record.items():
                out[key] = fn()
        self.calls += 1
        return out

    def after_step(self) -> None:
        """Run the ``after_step`` hook (if any)."""
        if self.hook is not None:
            self.hook()
