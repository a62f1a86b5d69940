"""An episodic task read as one continuing chain, for the γ-free (average-reward) losses.

LSLSD-PG (:class:`~torchrl_nsg.objectives.LSLSDPGLoss`, thesis ch. 4.3, Algorithm 3) and
model-free NSG (:class:`~torchrl_nsg.objectives.NSGLoss`, ch. 6) estimate the gradient of the
average reward of one ergodic chain. A collector on an episodic gymnasium task yields episodes
whose ends the env resets; :class:`ContinuingChainLoss` joins them into one chain by adding,
after every episode end, the *reset transition* from the episode's final observation to the
reset one, with reward ``reset_reward`` and score ψ = 0 (the reset is not an action of the
policy). Its reward matters: on CartPole a reset that pays 1 like every other step makes the
average reward independent of the policy (a zero gradient), one that pays 0 does not
(docs/results.md, *The reset transition*).

The transitions are fed to the wrapped loss through its per-step face (``prepare``, ``step``,
``end_slice``; docs/design.md, *Two faces*), in time order, then the actor direction is read
once; ``loss_actor = -⟨θ, direction⟩`` (the policy's ``loss_actor``) puts −direction into the
actor's ``.grad``, so any torch optimizer moves the actor along it. A non-finite direction is
replaced by zeros (no step) and reported as ``diverged``.

One chain: the batch is ``[T]`` (one env). An episode that ends at a batch's last frame has its
reset observation in the next batch's first row, so that reset transition opens the next
forward call.

Several chains (``N`` envs of one learner, a loss built with ``chain_shape = (N,)``): the batch
is ``[N, T]`` and the loss steps all chains at once, one transition of each per step (its LSD
critic and statistics per chain, the estimate averaged over them). A chain whose episodes ended
within the batch has more transitions than the others (one per reset), so each chain has a
queue: a forward call feeds the K = min_c(queued + new) first transitions of every chain and
keeps the rest of each queue for the next call. A queue holds (the chain's resets so far) −
(the fewest resets of any chain), a few transitions; their ψ were taken with the θ of the
batch they were collected in, as the chain's other transitions of that batch.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_nsg.objectives.common import Transition

__all__ = ["ContinuingChainLoss"]


class ContinuingChainLoss(torch.nn.Module):
    """The TensorDict face of an LSD-based loss on an episodic collector's batches.

    Args:
        loss: an LSD-based streaming loss (LSLSD-PG, NSG: ``lsd_critic``, ``prepare``, ``step``,
            ``end_slice``, ``actor_direction``) of one learner (no population dim), of one chain
            or of ``chain_shape = (N,)`` chains.
        policy: the loss's score policy (e.g.
            :class:`~torchrl_nsg.modules.ActorScorePolicy`): ``score(obs, action) [T, d]``
            and ``loss_actor(direction)``.
        reset_reward: the reward of each reset transition.

    Input keys (``[*chains] = []`` or ``[N]``): ``observation [*chains, T, o]``, ``action
    [*chains, T, ...]``, ``("next", "observation")``, ``("next", "reward") [*chains, T, 1]``,
    ``("next", "done") [*chains, T, 1]``. Output keys (``out_keys``): ``loss_actor`` (scalar),
    ``direction_norm``, ``diverged`` (bool), ``reset_transitions`` (the count so far, over all
    chains) and ``queued_transitions`` (the longest chain queue after the call; 0 for one
    chain), all 0-d.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_nsg.modules import ActorScorePolicy, RandomFourierFeatures
        >>> from torchrl_nsg.objectives import ContinuingChainLoss, LSLSDPGLoss
        >>> from torchrl.modules import MLP, ProbabilisticActor
        >>> from tensordict.nn import TensorDictModule
        >>> from torch.distributions import Categorical
        >>> _ = torch.manual_seed(0)
        >>> net = TensorDictModule(MLP(in_features=2, out_features=2, num_cells=[8]),
        ...                        in_keys=["observation"], out_keys=["logits"])
        >>> actor = ProbabilisticActor(net, in_keys=["logits"], distribution_class=Categorical,
        ...                            return_log_prob=False)
        >>> policy = ActorScorePolicy(actor)
        >>> phi = RandomFourierFeatures(2, 4, generator=torch.Generator().manual_seed(1))
        >>> loss = ContinuingChainLoss(LSLSDPGLoss(policy, lsd_feature_map=phi), policy)
        >>> done = torch.zeros(6, 1, dtype=torch.bool); done[2] = True
        >>> batch = TensorDict({"observation": torch.randn(6, 2),
        ...     "action": torch.randint(0, 2, (6,)),
        ...     "next": {"observation": torch.randn(6, 2), "reward": torch.ones(6, 1),
        ...              "done": done}}, batch_size=[6])
        >>> out = loss(batch)
        >>> int(out["reset_transitions"]), bool(out["diverged"])
        (1, False)
    """

    out_keys: ClassVar[list[str]] = [
        "loss_actor",
        "direction_norm",
        "diverged",
        "reset_transitions",
        "queued_transitions",
    ]

    def __init__(self, loss: torch.nn.Module, policy, reset_reward: float = 0.0) -> None:
        super().__init__()
        for name in ("lsd_critic", "prepare", "step", "end_slice", "actor_direction"):
            if not hasattr(loss, name):
                raise ValueError(
                    f"loss: {type(loss).__name__} has no {name!r}; ContinuingChainLoss wraps an "
                    "LSD-based streaming loss (LSLSD-PG, NSG)"
                )
        if tuple(getattr(policy, "population_shape", ())):
            raise ValueError("policy: ContinuingChainLoss runs one learner (no population dim)")
        chains = tuple(getattr(loss, "chain_shape", ()))
        if len(chains) > 1:
            raise ValueError(f"loss: chain_shape must be () or (N,), got {chains}")
        if not math.isfinite(float(reset_reward)):
            raise ValueError(f"reset_reward: must be finite, got {reset_reward}")
        self.loss, self.policy = loss, policy
        self.reset_reward = float(reset_reward)
        n = chains[0] if chains else 1
        # per chain: a final observation awaiting its reset one, and the queued transitions
        self._pending: list[torch.Tensor | None] = [None] * n
        self._queue: list[Transition | None] = [None] * n
        self.reset_transitions = 0

    @property
    def chain_shape(self) -> tuple[int, ...]:
        """The chains' shape, the wrapped loss's: () for one chain, (N,) for N."""
        return tuple(getattr(self.loss, "chain_shape", ()))

    @property
    def dtype(self) -> torch.dtype:
        """The wrapped loss's floating dtype (its LSD estimate's)."""
        return self.loss.lsd_critic.omega.dtype

    def _chain_rows(self, c: int, obs, act, rew, nxt, psi, done) -> Transition:
        """Chain ``c``'s transitions of one batch (``obs [T, o]``, …, ``done [T]``) as rows
        ``[L, ...]``: its queue, then the batch's transitions with a reset transition after
        every episode end (one at the last frame waits for the next batch)."""
        T = obs.shape[0]
        zero_psi = psi.new_zeros((1, psi.shape[-1]))
        r0 = torch.full_like(rew[:1], self.reset_reward)
        parts: list[tuple] = []
        if self._queue[c] is not None:
            parts.append(self._queue[c][:5])

        def reset(final: torch.Tensor, start: torch.Tensor) -> None:
            self.reset_transitions += 1
            parts.append((final.unsqueeze(0), act[:1], r0, start.unsqueeze(0), zero_psi))

        if self._pending[c] is not None:
            reset(self._pending[c], obs[0])
            self._pending[c] = None
        cols, t0 = (obs, act, rew, nxt, psi), 0
        for t in done.nonzero().flatten().tolist():
            parts.append(tuple(x[t0 : t + 1] for x in cols))
            if t + 1 < T:
                reset(nxt[t], obs[t + 1])
            else:
                self._pending[c] = nxt[t].clone()
            t0 = t + 1
        if t0 < T:
            parts.append(tuple(x[t0:] for x in cols))
        return Transition(*(torch.cat(col) for col in zip(*parts, strict=True)))

    def transitions(self, batch: TensorDictBase) -> list[Transition]:
        """The transitions fed for ``batch`` (``[T]`` or ``[N, T]``), one per step in time
        order: one chain's, a reset transition after every episode end; for N chains each
        step stacks one transition of every chain (``[N, ...]``) and the chains' surplus
        stays queued (module docstring)."""
        obs, act = batch["observation"], batch["action"]
        nxt = batch["next", "observation"]
        rew = batch["next", "reward"].reshape(batch.shape).to(self.dtype)
        done = batch["next", "done"].reshape(batch.shape)
        with torch.no_grad():
            psi = self.policy.score(obs, act).to(self.dtype)  # [*chains, T, d]
        if not self.chain_shape:
            rows = self._chain_rows(0, obs, act, rew, nxt, psi, done)
            return [Transition(*col) for col in zip(*rows[:5], strict=True)]
        rows = [
            self._chain_rows(c, obs[c], act[c], rew[c], nxt[c], psi[c], done[c])
            for c in range(batch.shape[0])
        ]
        K = min(r.observation.shape[0] for r in rows)
        for c, r in enumerate(rows):
            self._queue[c] = (
                Transition(*(x[K:] for x in r[:5])) if r.observation.shape[0] > K else None
            )
        fed = Transition(
            *(
                torch.stack([x[:K] for x in col], 1)
                for col in zip(*(r[:5] for r in rows), strict=True)
            )
        )
        return [Transition(*col) for col in zip(*fed[:5], strict=True)]

    def queued(self) -> int:
        """The longest chain queue (transitions waiting for the next call)."""
        return max((0 if q is None else q.observation.shape[0]) for q in self._queue)

    def forward(self, batch: TensorDictBase) -> TensorDictBase:
        loss = self.loss
        want = len(self.chain_shape) + 1
        if batch.ndim != want or tuple(batch.shape[:-1]) != self.chain_shape:
            what = "one chain, a batch [T]"
            if self.chain_shape:
                what = f"{self.chain_shape[0]} chains, a batch [N, T]"
            raise ValueError(f"batch: ContinuingChainLoss reads {what}; got {tuple(batch.shape)}")
        with torch.no_grad():
            trs = self.transitions(batch)
            loss.prepare(torch.Size(self.chain_shape))
            for tr in trs:
                loss.step(tr)
            loss.end_slice()
            w = loss.actor_direction(*(tr.score for tr in trs)).detach().clone()
        bad = not bool(torch.isfinite(w).all())
        return TensorDict(
            {
                "loss_actor": self.policy.loss_actor(torch.zeros_like(w) if bad else w),
                "direction_norm": w.norm(),
                "diverged": torch.tensor(bad),
                "reset_transitions": torch.tensor(self.reset_transitions),
                "queued_transitions": torch.tensor(self.queued()),
            },
            batch_size=[],
        )
