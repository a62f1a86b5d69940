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
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key, unravel_key_list
from torch import nn
from torchrl.objectives import LossModule

from torchrl_nsg._validation import (
    check_in_range,
    check_slice,
    check_tensordict,
    per_learner,
    tensordict_entry,
)
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import adopt_saved_shapes, step_flag

__all__ = [
    "DEFAULT_FISHER_FORGETTING",
    "LossConventions",
    "StreamingLoss",
    "Transition",
    "basis_size",
    "read_slice",
]

#: forgetting ρ of the running Fisher length ‖d‖_F̂ (:meth:`StreamingLoss.configure_fisher_step`):
#: an exponential window of about 1 / (1 − ρ) = 1000 transitions.
DEFAULT_FISHER_FORGETTING = 0.999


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


def basis_size(actor_network: ScorePolicy, feature_map: Callable | None, dtype: torch.dtype) -> int:
    """The number e of features of a critic's basis on the policy's observation: the
    observation's own length without ``feature_map``, else the last dim of the map's output
    on a zero observation (one call, no graph).

    Examples:
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> policy, dtype = SigmoidPolicy(3), torch.float64
        >>> basis_size(policy, None, dtype), basis_size(policy, lambda s: s[..., :2], dtype)
        (3, 2)
    """
    if feature_map is None:
        return actor_network.feature_shape[0]
    with torch.no_grad():
        probe = torch.zeros(actor_network.feature_shape, dtype=dtype)
        return int(feature_map(probe).shape[-1])


def read_slice(
    td: TensorDictBase, keys, policy: ScorePolicy, dtype: torch.dtype
) -> list[Transition]:
    """The transitions of a collected slice ``[*pop, *rest, T]`` in time order.

    ``keys`` is a loss's ``tensor_keys`` (``observation``, ``action``, ``reward``,
    ``next_observation``, ``done``, ``terminated``). ψ is computed for the whole slice in one
    :meth:`~torchrl_nsg.modules.ScorePolicy.score` call; rewards become ``[*pop, *rest]`` in
    ``dtype``. A missing key or a reward of the wrong shape is refused naming the key; anything
    but a TensorDict is refused naming ``tensordict``. The values are not read back: a NaN
    observation or reward of one learner is contained by the losses (that learner is flagged
    ``diverged``, the others are unchanged)."""
    batch = check_slice(td)
    obs = tensordict_entry(td, keys.observation)
    act = tensordict_entry(td, keys.action)
    nxt = tensordict_entry(td, keys.next_observation)
    rew = tensordict_entry(td, keys.reward)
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
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NTDLoss
        >>> mdp = kakade_two_state()
        >>> policy = SigmoidPolicy(2, theta0=mdp.theta0)
        >>> loss = NTDLoss(policy, gamma=0.9)
        >>> loss.in_keys  # doctest: +NORMALIZE_WHITESPACE
        ['observation', 'action', ('next', 'reward'), ('next', 'observation'),
         ('next', 'done'), ('next', 'terminated')]
        >>> import torch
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
    #: the Fisher-length bound c of the actor step (``None``: the thesis's step; see
    #: :meth:`configure_fisher_step`).
    max_fisher_norm: float | torch.Tensor | None = None
    #: the bounded-gain monitors a loss may own (``torchrl_nsg._lms``) and the prefix of their
    #: output keys: ``gain``, ``gain_peak``, ``capped_share``.
    _gain_monitors: tuple[tuple[str, str], ...] = (
        ("gain_monitor", ""),
        ("baseline_gain_monitor", "baseline_"),
        ("value_critic.gain_monitor", "critic_"),
    )

    def _output_keys(self) -> list[NestedKey]:
        """``loss_actor``, ``diverged`` and the keys of :meth:`_outputs` and of the stability
        options (a dry call: its keys do not depend on the slice, only on the configuration)."""
        keys = ["loss_actor", "diverged"]
        with torch.no_grad():
            out = {**self._outputs([], False), **self._stability_outputs()}
            keys += [k for k in out if k not in keys]
        return keys

    # ----- the Fisher-length actor step (a stability option beyond the thesis) -----------------
    def configure_fisher_step(
        self,
        max_fisher_norm: float | torch.Tensor | None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
    ) -> None:
        """Bound the Fisher length of the actor's direction (docs/design.md, *Stability
        options*; off, ``None``, by default: the thesis's step, bit for bit).

        The direction d_t the actor moves along becomes d_t·min(1, c/‖d_t‖_F̂) with c =
        ``max_fisher_norm`` (one number or one per learner ``[*pop]``) and
        ‖d_t‖_F̂² = ‖d_t‖²·m/n, m/n the running mean of the Rayleigh quotient
        (ψ_kᵀd_k)²/‖d_k‖² over the learner's recent transitions k ≤ t
        (m := ρm + (1 − ρ)(ψ_tᵀd_t)²/‖d_t‖², n := ρn + (1 − ρ), both from 0, so m/n is the mean
        with weights ρᵏ; ρ = ``fisher_forgetting`` ∈ (0, 1); several chains: the mean over
        them). Since E{(ψᵀd)²} = dᵀF̄_a d (F̄_a the policy's Fisher matrix under the state
        distribution of the samples, eq 5.7), ‖d‖_F̂² estimates dᵀF̄_a d, and one step
        θ := θ + α·d·min(1, c/‖d‖_F̂) changes the policy by a KL divergence of about
        ½α²·min(‖d‖_F̂, c)² ≤ α²c²/2: α then bounds the step's KL as the metric-length rule of
        chapter 5 does for the exact learners. (Averaging the quotient, not (ψᵀd)² itself,
        lets the estimate follow a change of ‖d‖ at once; the plain running mean of (ψᵀd)²
        lags behind a direction that grows and let single steps exceed the bound twelvefold
        in tests/test_stability.py's setting, the quotient's 1.6-fold.) Both faces apply it
        (:meth:`actor_direction`). Outputs ``fisher_norm`` ‖d‖_F̂ and ``fisher_scale`` ``[*pop]``.

        Examples:
            >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
            >>> from torchrl_nsg.modules import SigmoidPolicy
            >>> from torchrl_nsg.objectives import NTDLoss
            >>> mdp = kakade_two_state()
            >>> policy = SigmoidPolicy(2, population_shape=(3,), theta0=mdp.theta0)
            >>> loss = NTDLoss(policy, gamma=0.9, alpha_w=0.5, max_fisher_norm=0.01)
            >>> import torch
            >>> _ = torch.manual_seed(0)
            >>> out = loss(FiniteMDPEnv.from_mdp(mdp, batch_size=(3,), seed=0).rollout(50, policy))
            >>> bool((out["fisher_norm"] > 0.01).all()), bool((out["fisher_scale"] < 1).all())
            (True, True)
        """
        pop = self.actor_network.population_shape
        if max_fisher_norm is not None:
            max_fisher_norm = per_learner(
                "max_fisher_norm", max_fisher_norm, 0.0, math.inf, pop,
                low_inclusive=False, high_inclusive=False,
            )  # fmt: skip
        rho = check_in_range(
            "fisher_forgetting", fisher_forgetting, 0.0, 1.0,
            low_inclusive=False, high_inclusive=False,
        )  # fmt: skip
        self.max_fisher_norm, self.fisher_forgetting = max_fisher_norm, rho
        if max_fisher_norm is None:
            return
        dtype = self.actor_network.theta.dtype
        self.fisher_weight_step = 1.0 - rho
        c2 = (torch.as_tensor(max_fisher_norm, dtype=dtype) ** 2).expand(pop).clone()
        # c² per learner (a graph input of the compiled chunks, not a setting); the weight n
        # runs towards c² rather than 1 (n = c²Σ(1 − ρ)ρᵏ), which saves a product per step
        self.register_buffer("fisher_c2", c2, persistent=False)
        for name in ("fisher_sum", "fisher_weight"):
            self.register_buffer(name, torch.zeros(pop, dtype=dtype))
        self.register_buffer("fisher_scale", torch.ones(pop, dtype=dtype))

    def actor_direction(self, *scores: torch.Tensor) -> torch.Tensor:
        """The direction the actor moves along ``[*pop, d]``: :meth:`direction`, scaled to a
        Fisher length of at most ``max_fisher_norm`` when that is set (after the running mean
        took in the transitions' scores ψ ``[*pop, *rest, d]``, one tensor per time step, in
        order); without it, :meth:`direction` itself."""
        w = self.direction()
        dd = self.__dict__
        if dd.get("max_fisher_norm") is None:  # (not LossModule's __getattr__: every step)
            return w
        b = self._buffers
        m, n, c2, a = b["fisher_sum"], b["fisher_weight"], b["fisher_c2"], dd["fisher_weight_step"]
        ww = torch.linalg.vecdot(w, w)
        inv_ww = ww.clamp_min(torch.finfo(w.dtype).tiny).reciprocal_()
        for psi in scores:
            if psi.ndim != w.ndim:
                npop = len(self.actor_network.population_shape)
                q = torch.linalg.vecdot(
                    psi, w.reshape(*w.shape[:-1], *[1] * (psi.ndim - w.ndim), -1)
                )
                q = q.square_().flatten(npop).mean(-1)
            else:
                q = torch.linalg.vecdot(psi, w).square_()
            # m := lerp(m, (ψᵀd)²/‖d‖², 1 − ρ) (the Rayleigh quotient) and n := lerp(n, c², 1 − ρ)
            # in one call (the two lerp_ kernels, one dispatch)
            torch._foreach_lerp_((m, n), (q.mul_(inv_ww), c2), a)
        # min(1, c/‖d‖_F̂)² = min(1, c²·n₁/(m‖d‖²)) with n = c²·n₁; m = 0 gives 1, a NaN
        # direction stays NaN
        scale = torch.mul(m, ww, out=b["fisher_scale"])
        scale = torch.div(n, scale, out=scale).clamp_max_(1.0).sqrt_()
        return w * scale.unsqueeze(-1)

    def _stability_outputs(self) -> dict[str, torch.Tensor]:
        """The diagnostics of the stability options in force (none by default): each bounded
        recursion's ``*gain``, ``*gain_peak``, ``*capped_share`` and the Fisher step's
        ``fisher_norm``, ``fisher_scale`` ``[*pop]``."""
        out: dict[str, torch.Tensor] = {}
        for mon, prefix in self._monitors():
            out.update(mon.outputs(prefix))
        if self.max_fisher_norm is not None:
            out["fisher_norm"] = self.fisher_norm()
            out["fisher_scale"] = self.fisher_scale.clone()
        return out

    def reset_gain_diagnostics(self) -> None:
        """Restart the peak gain and the capped share of every bounded recursion the loss owns
        (``max_gain``; e.g. once per episode or record interval)."""
        for mon, _ in self._monitors():
            mon.reset()

    def _monitors(self) -> list:
        """The bounded-gain monitors the loss owns, with their output prefixes."""
        out = []
        for path, prefix in self._gain_monitors:
            mon = self
            for part in path.split("."):
                mon = getattr(mon, part, None)
            if mon is not None:
                out.append((mon, prefix))
        return out

    def fisher_norm(self) -> torch.Tensor | None:
        """The running Fisher length ‖d‖_F̂ of the current direction ``[*pop]`` (NaN before any
        step; ``None`` unless ``max_fisher_norm`` is set)."""
        if self.max_fisher_norm is None:
            return None
        w = self.direction()
        m, n = self.fisher_sum, self.fisher_weight / self.fisher_c2
        return (torch.linalg.vecdot(w, w) * m / n).sqrt()

    #: the trace buffers whose chain dims the first slice fixes: a checkpoint gives them its
    #: saved shapes before the values are loaded (``modules.value_critic.adopt_saved_shapes``).
    _traces: tuple[str, ...] = ()

    def _load_from_state_dict(self, state_dict, prefix: str, *args, **kwargs) -> None:
        adopt_saved_shapes(self, state_dict, prefix, self._traces)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _ensure_trace(self, name: str, chains: torch.Size, width: int, like: torch.Tensor) -> None:
        """Give the trace buffer ``name`` the shape ``[*chains, width]`` (zeros with ``like``'s
        dtype and device) when it has another one; refused naming the observation key once the
        loss has taken a step (``steps`` > 0): the chain shape is fixed by the first slice."""
        trace = getattr(self, name)
        want = (*chains, width)
        if trace.shape == want:
            return
        if int(self.steps) != 0:
            raise ValueError(
                f"{self.tensor_keys.observation}: the chain shape changed from "
                f"{tuple(trace.shape[:-1])} to {tuple(chains)} after {int(self.steps)} steps"
            )
        setattr(self, name, torch.zeros(want, dtype=like.dtype, device=like.device))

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
        self._keep_scores(tr.score for tr in trs)
        return outs

    def _keep_scores(self, scores) -> None:
        """Hand the consumed slice's scores ψ_t ``[*pop, *rest, d]`` (in time order) to the
        Fisher-length step of :meth:`forward` (kept only when that option is on); every
        ``consume`` calls it."""
        if self.max_fisher_norm is not None:
            self.__dict__["_slice_scores"] = tuple(scores)

    def forward(self, tensordict: TensorDictBase, update: bool | None = None) -> TensorDict:
        """Consume ``tensordict`` (unless ``update=False``) and return ``loss_actor`` with the
        subclass's diagnostics. Anything but a TensorDict, a missing key or an entry of the
        wrong shape is refused with a ValueError naming it (see :func:`read_slice`)."""
        update = self.update_default if update is None else bool(update)
        if update:
            check_tensordict(tensordict)  # before a subclass's consume reads its batch size
        outs = self.consume(tensordict) if update else []
        with torch.no_grad():
            w = self.actor_direction(*self.__dict__.pop("_slice_scores", ())).detach().clone()
        diverged = ~torch.isfinite(w).all(-1)
        step = torch.where(diverged.unsqueeze(-1), torch.zeros_like(w), w)
        entries = {"loss_actor": self.actor_network.loss_actor(step), "diverged": diverged}
        entries.update(self._outputs(outs, update))
        entries.update(self._stability_outputs())
        return TensorDict(entries, batch_size=[])
