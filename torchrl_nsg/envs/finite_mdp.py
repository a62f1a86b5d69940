"""Finite MDPs as batched TorchRL environments.

:class:`FiniteMDPEnv` runs ``prod(batch_size)`` independent Markov chains of a finite MDP (thesis
ch. 2.1: states S, actions A, transition probabilities p(s'|s, a), rewards r(s, a, s')) in one
tensor step. Every chain may share one MDP or have its own, so that a population of learners
(docs/design.md#population-convention) each acting in its own random MDP is one environment.

The task is continuing (average-reward setting, eq 2.6): ``done`` and ``terminated`` are always
``False``; they exist only because TorchRL requires the entries.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_nsg._tracing import tracing
from torchrl_nsg._validation import (
    check_action_tensor,
    check_distribution_tensor,
    check_features,
    check_float_dtype,
    check_int,
    check_shape,
    check_transition_tensor,
)
from torchrl_nsg.envs.generators import FiniteMDP

__all__ = ["FiniteMDPEnv", "MDPTensors", "check_mdp_tensors", "env_generator"]


def _as_tensor(name: str, value, device: torch.device) -> torch.Tensor:
    """``value`` as a tensor on ``device`` (array-likes are converted); ValueError naming it."""
    if torch.is_tensor(value):
        return value.to(device)
    try:
        return torch.as_tensor(value, device=device)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name}: expected a tensor, got {type(value).__name__}") from None


def _leading(name: str, t: torch.Tensor, trailing: int, batch_size: torch.Size, what: str) -> bool:
    """Whether ``t``'s leading dims (all but ``trailing``) are the batch (``True``) or empty.

    Raises ValueError naming ``name`` when they are neither.
    """
    lead = t.shape[: t.ndim - trailing] if t.ndim >= trailing else None
    if lead is None:
        raise ValueError(f"{name}: expected a tensor {what}, got shape {tuple(t.shape)}")
    if len(lead) == 0:
        return False
    if lead == batch_size:
        return True
    raise ValueError(
        f"{name}: leading dims {tuple(lead)} of {what} must be empty (one MDP shared by all "
        f"chains) or equal batch_size={tuple(batch_size)} (one MDP per chain); got shape "
        f"{tuple(t.shape)}"
    )


class MDPTensors(NamedTuple):
    """Checked inputs of a finite-MDP environment (see :func:`check_mdp_tensors`)."""

    P: torch.Tensor  # [*M, S, A, S]
    R: torch.Tensor  # [*M, S, A, S]
    features: torch.Tensor  # [*M, S, *feature_shape]
    d0: torch.Tensor  # [*M, S] or [S]
    batch_size: torch.Size
    feature_shape: torch.Size
    n_states: int
    n_actions: int
    batched: tuple[bool, bool, bool, bool]  # per-chain (True) or shared: P, R, features, d0


def check_mdp_tensors(
    P,
    R,
    features,
    *,
    batch_size: Sequence[int] | int | torch.Size = (),
    initial_distribution=None,
    feature_ndim: int = 1,
    device: torch.device | str = "cpu",
    validate: bool = True,
) -> MDPTensors:
    """Check (and convert to tensors on ``device``) the tables of a finite MDP.

    Shapes: ``P``, ``R`` ``[*M, S, A, S]``, ``features`` ``[*M, S, *feature_shape]``
    (``feature_ndim`` trailing dims), ``initial_distribution`` ``[*M, S]`` (default uniform
    ``[S]``), where each tensor's ``*M`` is either empty or ``batch_size``. With ``validate``
    also the values: ``P`` stochastic, finite, non-negative and ergodic (thesis Assumption 1),
    ``R`` and ``features`` finite. Shapes are always checked. Every failure is a ValueError whose
    message starts with the offending field.
    """
    device = torch.device(device)
    batch_size = check_shape("batch_size", batch_size, allow_int=True)
    feature_ndim = check_int("feature_ndim", feature_ndim, 1, strict=False)

    P = _as_tensor("P", P, device)
    R = _as_tensor("R", R, device)
    features = _as_tensor("features", features, device)
    if P.ndim < 3 or P.shape[-1] != P.shape[-3]:
        raise ValueError(f"P: expected a tensor [*M, S, A, S], got shape {tuple(P.shape)}")
    S, A = P.shape[-1], P.shape[-2]
    if A < 1:
        raise ValueError(f"P: needs at least one action, got shape {tuple(P.shape)}")
    p_batched = _leading("P", P, 3, batch_size, "[*M, S, A, S]")
    if validate:
        check_transition_tensor("P", P, ergodic=True)
    elif not torch.is_floating_point(P):
        raise ValueError(f"P: expected a floating point tensor, got dtype {P.dtype}")

    if R.ndim < 3 or R.shape[-3:] != P.shape[-3:]:
        raise ValueError(
            f"R: expected shape [*M, S={S}, A={A}, S={S}] like P, got {tuple(R.shape)}"
        )
    r_batched = _leading("R", R, 3, batch_size, "[*M, S, A, S]")
    if not torch.is_floating_point(R):
        raise ValueError(f"R: expected a floating point tensor, got dtype {R.dtype}")
    if validate and not torch.isfinite(R).all():
        raise ValueError("R: contains NaN or infinite entries")

    ntrail = 1 + feature_ndim
    if features.ndim < ntrail or features.shape[features.ndim - ntrail] != S:
        raise ValueError(
            f"features: expected shape [*M, S={S}, *feature_shape] with {feature_ndim} "
            f"feature dim(s), got {tuple(features.shape)}"
        )
    f_batched = _leading("features", features, ntrail, batch_size, "[*M, S, *feature_shape]")
    feature_shape = features.shape[features.ndim - feature_ndim :]
    if validate:
        check_features("features", features.flatten(-feature_ndim), S)
    elif not torch.is_floating_point(features):
        raise ValueError(f"features: expected a floating point tensor, got dtype {features.dtype}")

    if initial_distribution is None:
        d0 = torch.full((S,), 1.0 / S, dtype=P.dtype, device=device)
    else:
        d0 = _as_tensor("initial_distribution", initial_distribution, device)
        if d0.ndim < 1:
            raise ValueError(
                "initial_distribution: expected shape [S] or [*batch_size, S], got "
                f"{tuple(d0.shape)}"
            )
        check_distribution_tensor("initial_distribution", d0, S)
    d_batched = _leading("initial_distribution", d0, 1, batch_size, "[*batch_size, S]")
    return MDPTensors(
        P,
        R,
        features,
        d0,
        batch_size,
        torch.Size(feature_shape),
        S,
        A,
        (p_batched, r_batched, f_batched, d_batched),
    )


def env_generator(seed: int | None, device: torch.device | str = "cpu") -> torch.Generator:
    """An env's own generator for ``seed`` (``None``: a nondeterministic seed). The seed is
    mixed (splitmix64 constants) so that an env with ``seed=k`` next to ``torch.manual_seed(k)``
    does not draw the same uniforms for its transitions as the policy does for its actions
    (which silently biases the samples). The envs of this package seed themselves with it.

    Examples:
        >>> import torch
        >>> a, b = env_generator(3), torch.Generator().manual_seed(3)
        >>> bool(torch.rand(1, generator=a) != torch.rand(1, generator=b))
        True
    """
    rng = torch.Generator(device=device)
    if seed is None:
        rng.seed()
    else:
        rng.manual_seed((int(seed) * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) % (1 << 63))
    return rng


class FiniteMDPEnv(EnvBase):
    """A batch of independent chains of finite MDPs (continuing task).

    Args:
        P: ``[*M, S, A, S]`` transition probabilities p(s'|s, a), where ``*M`` is empty (one MDP
            shared by every chain) or equal to ``batch_size`` (one MDP per chain).
        R: ``[*M, S, A, S]`` rewards r(s, a, s') (its ``*M`` may differ from ``P``'s: empty or
            ``batch_size``).
        features: ``[*M, S, *feature_shape]`` observation of each state, φ(s); ``feature_shape``
            has ``feature_ndim`` dims (``(n,)`` for :class:`~torchrl_nsg.modules.SigmoidPolicy`,
            ``(A, n)`` with ``feature_ndim=2`` for the per-action features of
            :class:`~torchrl_nsg.modules.SoftmaxPolicy`).

    Keyword Args:
        batch_size: number of chains, any shape (``()`` = a single chain).
        initial_distribution: ``[S]`` or ``[*batch_size, S]`` distribution of s₀ (default
            uniform). The average-reward quantities do not depend on it (ergodicity).
        feature_ndim: number of trailing feature dims of ``features`` (default 1).
        dtype: dtype of ``observation`` and ``reward`` (default float64, like the exact layer).
        seed: seed of the environment's own ``torch.Generator``; ``None`` draws one from torch's
            global RNG (so ``torch.manual_seed`` makes construction reproducible).
        device: device of every tensor.
        validate: check the inputs (finite, non-negative stochastic ``P`` of an ergodic MDP —
            thesis Assumption 1 —, finite ``R`` and features, a proper initial distribution) and
            actions (integers in ``[0, A)``; a fractional float is refused, not truncated) at each
            step. Shapes (of the tables and of ``action``) are always checked.

    Keys:
        ``observation`` ``[*batch, *feature_shape]`` (φ(s), Unbounded spec), ``state``
        ``[*batch]`` (int64 index, Categorical(S)); input ``action`` ``[*batch]`` (int64 index,
        Categorical(A)); ``("next", "reward")`` ``[*batch, 1]``; ``done``/``terminated``
        ``[*batch, 1]``, always ``False``.

    The environment is stateful (like a gym environment): :meth:`step` moves each chain from its
    current state, kept internally, whatever ``state`` the input tensordict holds. Next states are
    drawn for all chains at once by inverting a precomputed cumulative table of P with one uniform
    draw per chain. ``_reset`` in the reset tensordict (shape ``[*batch, 1]``) resets only the
    selected chains; a ``_step`` mask steps only the selected chains.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> env = FiniteMDPEnv.from_mdp(kakade_two_state(), batch_size=(3,), seed=0)  # 3 chains
        >>> td = env.rollout(5)  # random actions
        >>> td.shape, td["observation"].shape, td["next", "reward"].shape
        (torch.Size([3, 5]), torch.Size([3, 5, 2]), torch.Size([3, 5, 1]))
        >>> obs = env.reset_tensors()  # the plain-tensor face used by training.run_online
        >>> obs, reward, done, terminated = env.step_tensors(torch.tensor([0, 1, 0]))
        >>> env.state.tolist(), reward.shape
        ([1, 0, 1], torch.Size([3]))
    """

    batch_locked = True

    def __init__(
        self,
        P: torch.Tensor,
        R: torch.Tensor,
        features: torch.Tensor,
        *,
        batch_size: Sequence[int] | int | torch.Size = (),
        initial_distribution: torch.Tensor | None = None,
        feature_ndim: int = 1,
        dtype: torch.dtype = torch.float64,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        validate: bool = True,
    ) -> None:
        device = torch.device(device)
        check_float_dtype("dtype", dtype)
        m = check_mdp_tensors(
            P,
            R,
            features,
            batch_size=batch_size,
            initial_distribution=initial_distribution,
            feature_ndim=feature_ndim,
            device=device,
            validate=validate,
        )
        batch_size, S, A = m.batch_size, m.n_states, m.n_actions
        P, R, features, d0, feature_shape = m.P, m.R, m.features, m.d0, m.feature_shape
        p_batched, r_batched, f_batched, d_batched = m.batched

        super().__init__(device=device, batch_size=batch_size)
        self.n_states = S
        self.n_actions = A
        self.feature_shape = torch.Size(feature_shape)
        self.validate = bool(validate)
        self._dtype = dtype
        self.P, self.R, self.features, self.initial_distribution = P, R, features, d0

        # ---- precomputed flat tables -----------------------------------------------------
        # cumulative rows of P, normalized so that the last entry is exactly 1: a zero-probability
        # trailing state then has cdf == 1 and is never drawn (u < 1).
        cdf = P.cumsum(-1)
        cdf = cdf / cdf[..., -1:]
        self._cdf = cdf.reshape(-1, S)[:, :-1].contiguous()  # [Mp*S*A, S-1]
        self._rew = R.to(dtype).reshape(-1)  # [Mr*S*A*S], in the reward's dtype (dtype)
        self._feat = features.to(dtype).reshape(-1, *feature_shape)  # [Mf*S, *feature_shape]
        cdf0 = d0.cumsum(-1)
        cdf0 = cdf0 / cdf0[..., -1:]
        self._cdf0 = cdf0.reshape(-1, S)[:, :-1].contiguous()  # [Md, S-1]
        n = math.prod(batch_size)
        chain = torch.arange(n, device=device).reshape(batch_size)  # [*batch]
        zero = torch.zeros(batch_size, dtype=torch.long, device=device)
        # row offsets of each chain's P, R and features (None: all 0, one table or one chain)
        several = n > 1
        self._p_base = chain * (S * A) if p_batched and several else None
        self._r_base = chain * (S * A) if r_batched and several else None
        self._f_base = chain * S if f_batched and several else None
        self._d_row = chain if d_batched else zero
        self._state: torch.Tensor | None = None  # [*batch] current states
        self._flat = len(batch_size) == 1  # [n] chains: no reshapes needed per step
        self._flat_observation = self._flat and len(feature_shape) == 1
        self._dev = device
        #: ``[n, 1]`` templates of the transition and reset uniforms (their dtype and device)
        self._u_step = torch.empty((n, 1), dtype=self._cdf.dtype, device=device)
        self._u_reset = torch.empty((n, 1), dtype=self._cdf0.dtype, device=device)

        # ---- specs ---------------------------------------------------------------------------
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*batch_size, *feature_shape), dtype=dtype, device=device),
            state=Categorical(S, shape=batch_size, dtype=torch.long, device=device),
            shape=batch_size,
            device=device,
        )
        self.action_spec = Categorical(A, shape=batch_size, dtype=torch.long, device=device)
        self.reward_spec = Unbounded(shape=(*batch_size, 1), dtype=dtype, device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device),
            shape=batch_size,
            device=device,
        )
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    # ----- construction ------------------------------------------------------------------------
    @classmethod
    def from_mdp(
        cls, mdp: FiniteMDP, batch_size: Sequence[int] | int | None = None, **kwargs
    ) -> FiniteMDPEnv:
        """Environment of a :class:`~torchrl_nsg.envs.FiniteMDP` (``P``, ``R``, ``features``).

        ``batch_size`` defaults to the MDP's batch shape (one chain per MDP); an unbatched MDP
        with a ``batch_size`` is shared by all chains. Other keywords go to the constructor.
        """
        if batch_size is None:
            batch_size = mdp.batch_shape
        return cls(mdp.P, mdp.R, mdp.features, batch_size=batch_size, **kwargs)

    # ----- EnvBase API ---------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        """Seed the env's own generator (:func:`env_generator`)."""
        self._rng = env_generator(seed, self.device)

    def _draw(
        self,
        table: torch.Tensor,
        rows: torch.Tensor,
        like: torch.Tensor,
        u: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Inverse-CDF draw, one uniform per chain from the env's generator (or from ``u``).

        ``table[K, S-1]`` holds cumulative probabilities (without the final 1), ``rows[*batch]``
        the row of each chain; returns indices ``[*batch]`` in ``[0, S)``: the number of entries
        of the row that are <= u, drawn as ``torch.rand((n, 1), dtype=table.dtype)`` would
        (``like``: an ``[n, 1]`` tensor of that dtype and the env's device, ``_u_step`` or
        ``_u_reset``). ``u [*batch]`` in [0, 1), when given, replaces the draw.
        """
        flat = self._flat
        cdf = torch.index_select(table, 0, rows if flat else rows.reshape(-1))  # [n, S-1]
        if u is None:  # torch.rand's numbers (an empty tensor filled), without parsing a shape
            u = torch.empty_like(like, memory_format=torch.contiguous_format)
            u.uniform_(generator=self._rng)
        else:
            u = u.reshape(cdf.shape[0], 1).to(cdf.dtype)
        if tracing():  # the same count, fused (searchsorted is an extern call)
            idx = (cdf <= u).sum(-1, keepdim=True)
        else:
            idx = torch.searchsorted(cdf, u, right=True)
        return idx.squeeze(-1) if flat else idx.reshape(self.batch_size)

    def _output(self, state: torch.Tensor, **extra: torch.Tensor) -> TensorDict:
        """Observation entries (and ``extra``) of ``state[*batch]`` as a TensorDict."""
        shape = (*self.batch_size, 1)
        source = {
            "observation": self._observe(state),
            "state": state,
            "done": torch.zeros(shape, dtype=torch.bool, device=self.device),
            "terminated": torch.zeros(shape, dtype=torch.bool, device=self.device),
            **extra,
        }
        # every entry is built here with the right batch shape and device: skip the checks
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def _set_state(self, state: torch.Tensor) -> None:
        # plain attribute write: nn.Module.__setattr__ costs more than the rest of a step
        self.__dict__["_state"] = state

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """Draw s₀ ~ ``initial_distribution`` for every chain (or those flagged by ``_reset``)."""
        s0 = self._draw(self._cdf0, self._d_row, self._u_reset)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and self._state is not None:
            s0 = torch.where(mask.reshape(self.batch_size), s0, self._state)
        self._set_state(s0)
        return self._output(s0)

    def _assert_tensordict_shape(self, tensordict: TensorDictBase) -> None:
        """The check :meth:`step` and :meth:`reset` make first (TorchRL's, whose RuntimeError
        named no field): a tensordict whose batch size is not ``batch_size`` is refused with a
        ValueError naming ``action`` when it carries one (the wrong number of actions: one per
        chain is expected), ``tensordict`` otherwise."""
        if tensordict.batch_size == self.batch_size:
            return
        action = tensordict.get("action", None)
        have = f"batch size {tuple(tensordict.batch_size)}"
        if torch.is_tensor(action):
            raise ValueError(
                f"action: expected one action per chain, a tensordict of batch size "
                f"{tuple(self.batch_size)} (the env's batch_size); got {have} with action "
                f"shape {tuple(action.shape)}"
            )
        raise ValueError(
            f"tensordict: expected the env's batch_size {tuple(self.batch_size)}, got {have}"
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One transition s' ~ p(·|s, a) per chain, reward r(s, a, s')."""
        if self._state is None:
            raise RuntimeError("FiniteMDPEnv: call reset() before step()")
        s = self._state
        a = self._action_index(tensordict.get("action"))
        s_next, reward = self._transition(s, a)
        mask = tensordict.get("_step", None)
        if mask is not None:
            s_next = torch.where(mask.reshape(self.batch_size), s_next, s)
        self._set_state(s_next)
        return self._output(s_next, reward=reward.unsqueeze(-1))  # the table is in _dtype

    def _transition(
        self, s: torch.Tensor, a: torch.Tensor, u: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """s' ~ p(·|s, a) and r(s, a, s') ``[*batch]`` for states and actions ``[*batch]``
        (``u [*batch]``: the uniforms of the draw, default from the env's generator)."""
        sa = torch.add(a, s, alpha=self.n_actions)  # s·A + a
        p_base, r_base = self._p_base, self._r_base
        s_next = self._draw(self._cdf, sa if p_base is None else p_base + sa, self._u_step, u)
        r_row = sa if r_base is None else r_base + sa
        r_idx = torch.add(s_next, r_row, alpha=self.n_states)  # (base + sa)·S + s'
        if self._flat:
            return s_next, torch.index_select(self._rew, 0, r_idx)
        reward = torch.index_select(self._rew, 0, r_idx.reshape(-1)).reshape(self.batch_size)
        return s_next, reward

    def _observe(self, state: torch.Tensor) -> torch.Tensor:
        rows = state if self._f_base is None else self._f_base + state
        if self._flat_observation:
            return torch.index_select(self._feat, 0, rows)
        return torch.index_select(self._feat, 0, rows.reshape(-1)).reshape(
            *self.batch_size, *self.feature_shape
        )

    # ----- tensor face (the per-step path of torchrl_nsg.training.run_online) -------------------
    def reset_tensors(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Draw s₀ for every chain (or those of the bool ``mask [*batch]``) as :meth:`reset`
        does, with the same draws; returns the observation ``[*batch, *feature_shape]``."""
        s0 = self._draw(self._cdf0, self._d_row, self._u_reset)
        if mask is not None and self._state is not None:
            s0 = torch.where(mask.reshape(self.batch_size), s0, self._state)
        self._set_state(s0)
        return self._observe(s0)

    def step_tensors(
        self, action: torch.Tensor, uniform: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """One transition of every chain without a TensorDict: ``action [*batch]`` (integer
        indices, checked only when the env was built with ``validate=True``) ->
        ``(next_observation [*batch, *feature_shape], reward [*batch], done, terminated)``;
        ``done`` and ``terminated`` are ``None`` (a continuing task). Same draws from the env's
        generator as :meth:`step`, so both faces give the same chains. ``uniform [*batch]`` in
        [0, 1), when given, is used instead of the draw from the env's generator (which is then
        left untouched): the compiled chunks of :func:`~torchrl_nsg.training.run_online` draw a
        chunk's uniforms up front (:meth:`step_uniforms`)."""
        if self._state is None:
            raise RuntimeError("FiniteMDPEnv: call reset_tensors() before step_tensors()")
        if self.validate or action.shape != self.batch_size:
            a = self._action_index(action)
        else:
            a = action if action.dtype == torch.long else action.long()
        s_next, reward = self._transition(self._state, a, uniform)
        self._set_state(s_next)
        return self._observe(s_next), reward, None, None  # the reward table is in _dtype

    def step_uniforms(self, k: int) -> torch.Tensor:
        """``k`` steps' uniforms ``[k, *batch]`` for :meth:`step_tensors` ``(uniform=...)``,
        in one draw from the env's generator (not the bits ``k`` plain steps would draw)."""
        return torch.rand(
            (k, *self.batch_size), generator=self._rng, dtype=self._cdf.dtype, device=self._dev
        )

    def get_run_state(self) -> dict[str, torch.Tensor | None]:
        """The chains' current states and the env generator's state (for checkpoints)."""
        state = None if self._state is None else self._state.clone()
        return {"state": state, "rng": self._rng.get_state()}

    def set_run_state(self, run_state: dict[str, torch.Tensor | None]) -> None:
        """Restore what :meth:`get_run_state` returned (the chain shape must match)."""
        state = run_state["state"]
        if state is not None and tuple(state.shape) != tuple(self.batch_size):
            raise ValueError(
                f"run_state: saved chain shape {tuple(state.shape)} differs from the env's "
                f"batch size {tuple(self.batch_size)}"
            )
        self._set_state(None if state is None else state.to(self.device))
        self._rng.set_state(run_state["rng"])

    def _action_index(self, a: torch.Tensor) -> torch.Tensor:
        """The action indices ``[*batch]`` (int64) of an ``action`` entry of shape ``[*batch]`` or
        ``[*batch, 1]``; any other shape is refused (always: no data is read). With ``validate``
        every entry must be an integer in ``[0, A)`` (a float 1.7 is refused, not truncated; one
        host sync per step); without it the entries are cast to int64 unchecked."""
        if a.shape != self.batch_size:
            if a.shape != (*self.batch_size, 1):
                raise ValueError(
                    f"action: expected shape {tuple(self.batch_size)} (one action index per "
                    f"chain) or {(*self.batch_size, 1)}, got {tuple(a.shape)}"
                )
            a = a.reshape(self.batch_size)
        if self.validate:
            return check_action_tensor("action", a, self.n_actions)
        return a if a.dtype == torch.long else a.long()

    # ----- helpers -------------------------------------------------------------------------------
    @property
    def state(self) -> torch.Tensor | None:
        """Current states ``[*batch]`` (``None`` before the first reset)."""
        return self._state
