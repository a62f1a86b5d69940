"""What every streaming loss shares: the transition type and the slice-to-steps face.

**One recursion, two faces** (docs/design.md, *Streaming losses*). Each streaming estimator
writes its per-transition recursion once, as :meth:`StreamingLoss.step` on a :class:`Transition`
of plain tensors (``state, transition -> state``, in place on the module's buffers). The two
faces call that same method:

* the TorchRL face, :meth:`StreamingLoss.forward` on a collected slice ``[*pop, *rest, T]``:
  the keys are read and checked once per slice, the scores ψ are computed for the whole slice in
  one call, and the slice is fed to :meth:`~StreamingLoss.step` in time order;
* the per-step face, :func:`torchrl_nsg.training.run_online`, which builds a :class:`Transition`
  from the env's and policy's tensor methods and calls :meth:`~StreamingLoss.step` directly (no
  TensorDict, no autograd), then moves θ along :meth:`~StreamingLoss.direction`.

So both paths agree to rounding by construction (tests/test_run_online.py checks it).

**The TorchRL conventions** (:class:`LossConventions`, shared by every loss of the package):
``in_keys`` are the tensordict keys ``forward`` reads, taken from the accepted keys
(``tensor_keys``, so ``set_keys`` changes them); ``out_keys`` are the keys of the TensorDict
``forward`` returns (``loss_actor``, ``diverged`` and the loss's diagnostics; they follow the
configuration, e.g. an attached exact reference adds its keys; ``select_out_keys`` works);
``functional`` is ``False`` (no parameter is functionalized: the actor and the critics are
used as they are, their parameters and buffers are the loss's own); ``make_value_estimator``
raises a NotImplementedError that names the loss's own critic and how to configure it (the
streaming estimators read no advantage or value-target key, so there is nothing for a TorchRL
value estimator to compute).

**Shapes.** ``[*pop]`` are the learners (the policy's ``population_shape``), ``[*rest]`` the
chains of one learner (each with its own traces; per-step increments are averaged over them),
``d`` the number of policy parameters.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key, unravel_key_list
from torch import nn
from torchrl.objectives import LossModule

from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import step_flag

__all__ = ["LossConventions", "StreamingLoss", "Transition", "read_slice"]


class Transition(NamedTuple):
    """One time step of every chain, as plain tensors.

    Attributes:
        observation: s_t as the policy and critics read it, ``[*pop, *rest, *obs_shape]``.
        action: a_t, ``[*pop, *rest, *action_shape]``.
        reward: r_{t+1}, ``[*pop, *rest]`` (trailing singleton removed).
        next_observation: s_{t+1}, like ``observation``.
        score: ψ_t = ∇θ ln π(a_t|s_t), ``[*pop, *rest, d]``.
        done: bool ``[*pop, *rest]``: the episode ended after this step (``None``: continuing).
        terminated: bool ``[*pop, *rest]``: s_{t+1} is terminal, no bootstrap (``None``: never).
    """

    observation: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_observation: torch.Tensor
    score: torch.Tensor
    done: torch.Tensor | None = None
    terminated: torch.Tensor | None = None


def _entry(td: TensorDictBase, key: NestedKey) -> torch.Tensor:
    x = td.get(key, None)
    if x is None:
        raise ValueError(
            f"{key}: key not found in the tensordict (entries: {sorted(map(str, td.keys(True)))})"
        )
    return x


def read_slice(
    td: TensorDictBase, keys, policy: ScorePolicy, dtype: torch.dtype
) -> list[Transition]:
    """The transitions of a collected slice ``[*pop, *rest, T]`` in time order.

    ``keys`` is a loss's ``tensor_keys`` (``observation``, ``action``, ``reward``,
    ``next_observation``, ``done``, ``terminated``). ψ is computed for the whole slice in one
    :meth:`~torchrl_nsg.modules.ScorePolicy.score` call; rewards become ``[*pop, *rest]`` in
    ``dtype``. A missing key or a reward of the wrong shape is refused naming the key."""
    if td.batch_dims < 1:
        raise ValueError(
            "tensordict: expected batch dims [*population, *rest, T] with a time dim last, "
            f"got batch size {tuple(td.batch_size)}"
        )
    batch = td.batch_size
    obs = _entry(td, keys.observation)
    act = _entry(td, keys.action)
    nxt = _entry(td, keys.next_observation)
    rew = _entry(td, keys.reward)
    if rew.shape == (*batch, 1):
        rew = rew.squeeze(-1)
    if rew.shape != batch:
        raise ValueError(
            f"{keys.reward}: expected shape {tuple(batch)} or {(*batch, 1)}, got {tuple(rew.shape)}"
        )
    rew = rew.to(dtype)
    psi = policy.score(obs, act).to(dtype)
    done = step_flag(td, keys.done, batch)
    term = step_flag(td, keys.terminated, batch)
    tdim = td.batch_dims - 1
    out = []
    for t in range(batch[-1]):
        out.append(
            Transition(
                obs.select(tdim, t),
                act.select(tdim, t),
                rew[..., t],
                nxt.select(tdim, t),
                psi[..., t, :],
                None if done is None else done[..., t],
                None if term is None else term[..., t],
            )
        )
    return out


class LossConventions:
    """TorchRL's ``LossModule`` attributes made truthful, in one place (a mixin placed before
    ``LossModule`` in the bases; module docstring, *The TorchRL conventions*).

    A loss declares what it reads through its ``_AcceptedKeys`` (all fields, or the names in
    ``_in_key_fields`` when ``forward`` reads only some), and what it returns through
    :meth:`_output_keys` (default: the keys of ``forward``'s output as its ``_outputs`` builds
    them, so they cannot disagree).
    """

    #: names of the ``_AcceptedKeys`` fields ``forward`` reads (``None``: all of them).
    _in_key_fields: tuple[str, ...] | None = None
    #: why a loss has no critic module, for :meth:`make_value_estimator`'s message.
    _no_critic_reason: str = "its estimate is built from the loss's own statistics"

    @property
    def functional(self) -> bool:
        """``False``: nothing is functionalized (no ``convert_to_functional``); the actor's and
        the critics' own parameters and buffers are used and updated in place."""
        return False

    @property
    def in_keys(self) -> list[NestedKey]:
        """The tensordict keys ``forward`` reads, from ``tensor_keys`` (``set_keys`` applies),
        in declaration order, each once. Optional keys (e.g. ``("next", "done")``: read when
        present) are included."""
        keys = self.tensor_keys
        names = self._in_key_fields
        if names is None:
            names = [f.name for f in dataclasses.fields(keys)]
        out: list[NestedKey] = []
        for name in names:
            key = unravel_key(getattr(keys, name))
            if key not in out:
                out.append(key)
        return out

    @property
    def out_keys(self) -> list[NestedKey]:
        """The keys of the TensorDict ``forward`` returns with the current configuration (or
        the subset chosen by ``select_out_keys``)."""
        chosen = self.__dict__.get("_out_keys_chosen")
        if chosen is not None:
            return list(chosen)
        return self._output_keys()

    @out_keys.setter
    def out_keys(self, value) -> None:
        self.__dict__["_out_keys_chosen"] = unravel_key_list(list(value))

    def reset_out_keys(self):
        """Undo ``select_out_keys``: every output key again."""
        self.__dict__.pop("_out_keys_chosen", None)
        return super().reset_out_keys()

    def _output_keys(self) -> list[NestedKey]:
        raise NotImplementedError

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No TorchRL value estimator: the keys are read directly from ``tensor_keys``."""

    def make_value_estimator(self, value_type=None, **hyperparams):
        """Not available: the loss uses its own critic (named in the error), no TorchRL value
        estimator. Raises NotImplementedError saying which critic and how to configure it."""
        raise NotImplementedError(self._value_estimator_message())

    def _value_estimator_message(self) -> str:
        name = type(self).__name__
        head = (
            f"make_value_estimator: {name} uses no TorchRL value estimator (it reads no "
            "advantage or value-target key)"
        )
        names = dict.fromkeys(("value_critic", "lsd_critic", *self._modules))
        critics = []
        for attr in names:
            mod = getattr(self, attr, None) if "critic" in attr else None
            if isinstance(mod, nn.Module) and all(mod is not m for _, m in critics):
                critics.append((attr, mod))
        if not critics:
            return f"{head} and has no critic module: {self._no_critic_reason} (see help({name}))."
        params = inspect.signature(type(self).__init__).parameters
        parts, how = [], []
        for attr, mod in critics:
            extra = mod.extra_repr() or ", ".join(
                f"{k}={getattr(mod, k)!r}"
                for k in ("n_features", "gamma", "lam", "alpha_v")
                if isinstance(getattr(mod, k, None), (int, float))
            )
            parts.append(f"{attr} = {type(mod).__name__}({extra})")
            if attr in params:
                how.append(f"{attr}=")
        where = f"pass {' / '.join(how)} to {name}(...) or set" if how else "set"
        return (
            f"{head}; its critic is {', '.join(parts)}, trained by forward on the slices. "
            f"Configure it when building the loss: {where} the arguments of its default "
            f"critic (see help({name}))."
        )


class StreamingLoss(LossConventions, LossModule):
    """Base of the streaming score-based losses (NTD and its relatives).

    A subclass implements

    * :meth:`prepare` ``(chains)`` — shape the traces for the chain shape ``[*pop, *rest]``
      (called once before the first step, and again only after a reset);
    * :meth:`step` ``(transition)`` — the estimator's per-transition recursion (its equations
      written once), in place on the buffers; it may return a per-step diagnostic
      ``[*pop, *rest]`` (e.g. the TD error);
    * :meth:`end_slice` — work done once per slice rather than per step (e.g. a solve);
    * :meth:`direction` — the current estimate ``[*pop, d]`` the actor moves along;
    * :meth:`_outputs` — the loss's TensorDict entries.

    and inherits the accepted keys, :meth:`forward` over a slice and the ``loss_actor``
    convention: the policy's ``loss_actor(direction)`` (``−Σ θ·direction`` for a flat θ; over
    the actor's own parameters for an :class:`~torchrl_nsg.modules.ActorScorePolicy`) with the
    direction detached and zeroed for learners whose estimate is not finite (flagged
    ``diverged``), so ``SGD(lr=α)`` over the policy's parameters is θ := θ + α·direction.
    From :class:`LossConventions`: ``in_keys`` (the accepted keys ``forward`` reads),
    ``out_keys`` (``loss_actor``, ``diverged`` and the keys of :meth:`_outputs`),
    ``functional = False`` and ``make_value_estimator`` naming the loss's critic.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NTDLoss
        >>> mdp = kakade_two_state()
        >>> policy = SigmoidPolicy(2, theta0=mdp.theta0)
        >>> loss = NTDLoss(policy, gamma=0.9)
        >>> loss.in_keys  # doctest: +NORMALIZE_WHITESPACE
        ['observation', 'action', ('next', 'reward'), ('next', 'observation'),
         ('next', 'done'), ('next', 'terminated')]
        >>> _ = torch.manual_seed(0)
        >>> td = FiniteMDPEnv.from_mdp(mdp, seed=0).rollout(5, policy)  # a slice [T = 5]
        >>> list(loss(td).keys()) == loss.out_keys, loss.out_keys[:3]
        (True, ['loss_actor', 'diverged', 'npg_estimate'])
        >>> loss.functional
        False
        >>> loss.make_value_estimator()  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        NotImplementedError: make_value_estimator: NTDLoss uses no TorchRL value estimator ...
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by ``forward``.

        Attributes:
            observation: s_t (φ(s_t) for the finite policies), ``[*pop, *rest, T, ...]``.
            action: a_t, ``[*pop, *rest, T, ...]``.
            reward: r_{t+1}, ``[*pop, *rest, T, 1]``.
            next_observation: s_{t+1}.
            done: episode end after step t (optional), ``[*pop, *rest, T, 1]``.
            terminated: terminal s_{t+1}: no bootstrap (optional).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        next_observation: NestedKey = ("next", "observation")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ScorePolicy

    def _output_keys(self) -> list[NestedKey]:
        """``loss_actor``, ``diverged`` and the keys of :meth:`_outputs` (a dry call: its keys
        do not depend on the slice, only on the configuration)."""
        keys = ["loss_actor", "diverged"]
        with torch.no_grad():
            keys += [k for k in self._outputs([], False) if k not in keys]
        return keys

    # ----- to implement ------------------------------------------------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """Shape the per-chain state for chains ``[*pop, *rest]``."""

    def step(self, transition: Transition) -> torch.Tensor | None:
        """Consume one transition of every chain (the recursion, in place)."""
        raise NotImplementedError

    def end_slice(self) -> None:
        """Called after the last step of a slice (and by the runner before reading)."""

    def direction(self) -> torch.Tensor:
        """The current estimate ``[*pop, d]`` (not detached from the buffers: clone to keep)."""
        raise NotImplementedError

    def _outputs(self, step_outputs: list[torch.Tensor | None], updated: bool) -> dict:
        return {}

    # ----- the TorchRL face ----------------------------------------------------------------------
    @property
    def _dtype(self) -> torch.dtype:
        return self.actor_network.theta.dtype

    def consume(self, tensordict: TensorDictBase) -> list[torch.Tensor | None]:
        """Feed the slice's transitions to :meth:`step` in time order (then :meth:`end_slice`);
        returns the per-step outputs."""
        with torch.no_grad():  # ψ needs no graph: the estimators are not differentiated
            trs = read_slice(tensordict, self.tensor_keys, self.actor_network, self._dtype)
            if not trs:
                return []
            self.prepare(trs[0].score.shape[:-1])
            outs = [self.step(tr) for tr in trs]
            self.end_slice()
        return outs

    def forward(self, tensordict: TensorDictBase, update: bool | None = None) -> TensorDict:
        """Consume ``tensordict`` (unless ``update=False``) and return ``loss_actor`` with the
        subclass's diagnostics."""
        update = self.update_default if update is None else bool(update)
        outs = self.consume(tensordict) if update else []
        w = self.direction().detach().clone()
        diverged = ~torch.isfinite(w).all(-1)
        step = torch.where(diverged.unsqueeze(-1), torch.zeros_like(w), w)
        entries = {"loss_actor": self.actor_network.loss_actor(step), "diverged": diverged}
        entries.update(self._outputs(outs, update))
        return TensorDict(entries, batch_size=[])
