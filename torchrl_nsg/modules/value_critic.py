"""Linear state-value critics V̂(s) = vᵀφ(s): TD(λ) and LSTD(λ).

These are the value estimators of the thesis's actor-critic algorithms: the V̂ of NTD (Table 3.1,
``v := v + α_v δ_v z_v``), and the state-value baseline of GPOMDP and Konda's actor-critic in
chapter 4 (LSTD(0)). One implementation serves all of them.

**Time convention** (thesis ch. 2, eq 2.9): the reward r_{t+1} is earned on the transition
s_t → s_{t+1}, and V_γ(s) = E[Σ_{k≥1} γ^{k-1} r_{t+k} | s_t = s] (as
:func:`torchrl_nsg.exact.discounted` defines it). The TD error is
δ_t = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t).

**Shapes.** ``v`` is ``[*population, e]`` (``population_shape=()`` for a single learner). An input
slice has batch shape ``[*population, *rest, T]``: ``observation`` and ``("next", "observation")``
are ``[*population, *rest, T, e]``, ``("next", "reward")`` is ``[*population, *rest, T, 1]`` (or
``[..., T]``). The ``*rest`` dims are chains shared by one learner (e.g. ``[N]`` chains per learner,
or any env batch for a population of one): every chain has its own eligibility trace z, and the
per-step increments of one learner are averaged over its chains (with one chain this is exactly
the thesis's per-step update; with N chains a step size means the same as with one). Steps are
consumed in time order, one at a time, so feeding a slice of T steps or T slices of one step gives
the same state (bit for bit in practice).

**Streaming state.** Parameters and statistics (v, z, A, b, step counts) are buffers: they are in
``state_dict`` and are restored by ``load_state_dict`` even when the trace's chain shape differs
from a freshly constructed critic's. The task is continuing (no ``done`` handling: the traces run
on; call :meth:`reset_traces` between independent trajectories, or hand the losses a ``done``
entry: they reset the traces of the chains whose episode ended, see :func:`step_flag`).

**Feature maps.** ``feature_map`` (e.g. :class:`~torchrl_nsg.modules.NormalizedRBF` on the
pendulum's state) turns what the critic is given (``[*pop, *rest, *obs_shape]``) into φ(s)
``[*pop, *rest, e]``; without one the input is φ(s) itself.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_nsg._lms import GainMonitor, check_max_gain
from torchrl_nsg._tracing import host_any, tracing
from torchrl_nsg._validation import (
    check_float_dtype,
    check_in_range,
    check_int,
    check_positive,
    check_shape,
    check_slice,
    initial_tensor,
    tensordict_entry,
)

__all__ = [
    "LSTDLambdaValueCritic",
    "LinearValueCritic",
    "TDLambdaValueCritic",
    "adopt_saved_shapes",
    "resolve_value_critic",
    "step_flag",
]


def mean_over_chains(x: torch.Tensor, npop: int, ntrail: int) -> torch.Tensor:
    """Average ``x[*pop, *rest, *trail]`` over its ``*rest`` dims -> ``[*pop, *trail]``.

    ``npop`` is the number of population dims, ``ntrail`` the number of trailing (feature) dims.
    """
    nrest = x.ndim - npop - ntrail
    if nrest == 0:
        return x
    return x.flatten(npop, npop + nrest - 1).mean(npop)


class LinearValueCritic(nn.Module):
    """Base class: linear value V̂(s) = vᵀφ(s) with a per-chain eligibility trace.

    Args:
        n_features: e, the length of φ(s).
        gamma: discount rate γ ∈ [0, 1).
        lam: eligibility decay rate λ ∈ [0, 1] (thesis λ_v).
        population_shape: leading shape of independent learners (``()``: one learner).
        v0: initial value parameter, broadcastable to ``[*population, e]`` (default zeros).
        frozen: if ``True``, :meth:`update` only computes TD errors and changes no state (e.g.
            to run an NPG estimator against a known V̂).
        dtype: dtype of the parameters and statistics (default float64, like the exact layer).
        feature_map: optional module/callable mapping the critic's input
            ``[*pop, *rest, *obs_shape]`` to φ(s) ``[*pop, *rest, e]`` (``None``: the input is
            φ(s)). A module is a submodule (its buffers are in ``state_dict``).
        observation_key, next_observation_key, reward_key: tensordict keys read by
            :meth:`update`.

    Subclasses implement :meth:`_step_impl` (one time step) and may override :meth:`_finish`
    (called once at the end of every :meth:`update`).
    """

    def __init__(
        self,
        n_features: int,
        *,
        gamma: float,
        lam: float = 0.0,
        population_shape: Sequence[int] = (),
        v0: torch.Tensor | None = None,
        frozen: bool = False,
        dtype: torch.dtype = torch.float64,
        feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
        observation_key: NestedKey = "observation",
        next_observation_key: NestedKey = ("next", "observation"),
        reward_key: NestedKey = ("next", "reward"),
    ) -> None:
        super().__init__()
        if feature_map is not None and not callable(feature_map):
            raise ValueError(
                f"feature_map: expected a callable or None, got {type(feature_map).__name__}"
            )
        self.feature_map = feature_map
        check_int("n_features", n_features, 1, strict=False)
        check_float_dtype("dtype", dtype)
        self.n_features = int(n_features)
        self.gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
        self.lam = check_in_range("lam", lam, 0.0, 1.0)
        self.population_shape = check_shape("population_shape", population_shape)
        self.frozen = bool(frozen)
        self.observation_key = observation_key
        self.next_observation_key = next_observation_key
        self.reward_key = reward_key
        shape = (*self.population_shape, self.n_features)
        if v0 is None:
            v = torch.zeros(shape, dtype=dtype)
        else:
            v = initial_tensor("v0", v0, shape, dtype)
        self.register_buffer("v", v)
        #: eligibility traces ``[*population, *rest, e]``; the chain dims are fixed by the first
        #: update (or by a loaded state_dict).
        self.register_buffer("z", torch.zeros(shape, dtype=dtype))
        #: number of time steps consumed (all learners step together).
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        #: time steps since the traces were last reset (the chain shape is fixed while > 0).
        self.register_buffer("trace_steps", torch.zeros((), dtype=torch.long))
        self._resizable = ("z",)

    # ----- state handling ------------------------------------------------------------------
    def _load_from_state_dict(self, state_dict, prefix: str, *args, **kwargs) -> None:
        adopt_saved_shapes(self, state_dict, prefix, self._resizable)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _ensure_trace(self, batch: torch.Size) -> None:
        """Give the trace z the chain shape ``batch`` = ``[*population, *rest]`` of the input."""
        npop = len(self.population_shape)
        if batch[:npop] != self.population_shape:
            raise ValueError(
                f"{self.observation_key}: batch shape {tuple(batch)} must start with the "
                f"population shape {tuple(self.population_shape)}"
            )
        want = (*batch, self.n_features)
        if self.z.shape == want:
            return
        if int(self.trace_steps) != 0:
            raise ValueError(
                f"{self.observation_key}: the chain shape changed from "
                f"{tuple(self.z.shape[:-1])} to {tuple(batch)} after {int(self.trace_steps)} "
                "steps; "
                "call reset_traces() first"
            )
        self.z = torch.zeros(want, dtype=self.v.dtype, device=self.v.device)

    def reset_traces(self, mask: torch.Tensor | None = None) -> None:
        """Forget the eligibility traces (e.g. before a new, independent trajectory); the next
        update may then use another chain shape. With ``mask`` (bool ``[*pop, *rest]``, the
        chain shape of the traces) only the selected chains' traces are zeroed (episode ends)
        and the chain shape stays fixed."""
        if mask is not None:
            self.z.mul_((~mask.bool()).unsqueeze(-1).to(self.z.dtype))
            return
        self.z = torch.zeros(
            (*self.population_shape, self.n_features), dtype=self.v.dtype, device=self.v.device
        )
        self.trace_steps.zero_()

    def _v_for(self, features: torch.Tensor) -> torch.Tensor:
        """``v`` reshaped to broadcast against ``features[*pop, *rest, e]``."""
        if features.shape[-1] != self.n_features:
            raise ValueError(
                f"{self.observation_key}: expected {self.n_features} features in the last dim, "
                f"got {tuple(features.shape)}"
            )
        npop = len(self.population_shape)
        nb = features.ndim - 1
        if npop == 0:
            return self.v
        if features.shape[:npop] != self.population_shape:
            raise ValueError(
                f"{self.observation_key}: batch shape {tuple(features.shape[:-1])} must start "
                f"with the population shape {tuple(self.population_shape)}"
            )
        return self.v.reshape(*self.population_shape, *([1] * (nb - npop)), self.n_features)

    # ----- evaluation ------------------------------------------------------------------------
    def featurize(self, observation: torch.Tensor) -> torch.Tensor:
        """φ(s) ``[*batch, e]`` in the critic's dtype: ``feature_map(observation)``, or the
        input itself without a feature map."""
        if self.feature_map is not None:
            observation = self.feature_map(observation)
        return observation.to(self.v.dtype)

    def value(self, features: torch.Tensor) -> torch.Tensor:
        """V̂(s) = vᵀφ(s) ``[*batch]`` for the critic's input ``[*population, *rest, ...]``
        (mapped by ``feature_map`` when there is one)."""
        return self._value(self.featurize(features))

    def _value(self, phi: torch.Tensor) -> torch.Tensor:
        return (phi * self._v_for(phi)).sum(-1)

    def td_error(
        self, features: torch.Tensor, next_features: torch.Tensor, reward: torch.Tensor
    ) -> torch.Tensor:
        """δ = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t) ``[*batch]`` with the current v.

        ``reward`` is ``[*batch]`` or ``[*batch, 1]``.
        """
        phi, phi_next = self.featurize(features), self.featurize(next_features)
        reward = self._reward(reward, phi.shape[:-1])
        return reward + self.gamma * self._value(phi_next) - self._value(phi)

    @staticmethod
    def _reward(reward: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        if reward.shape == (*batch, 1):
            reward = reward.squeeze(-1)
        if reward.shape != batch:
            raise ValueError(
                f"reward: expected shape {tuple(batch)} or {(*batch, 1)}, got {tuple(reward.shape)}"
            )
        return reward

    # ----- learning ----------------------------------------------------------------------------
    def step(
        self,
        features: torch.Tensor,
        next_features: torch.Tensor,
        reward: torch.Tensor,
        terminal: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Consume one time step of every chain (``features[*pop, *rest, ...]``, mapped by
        ``feature_map`` when there is one); returns the TD errors δ_t ``[*pop, *rest]``
        computed with v *before* this step's update. ``terminal`` (bool ``[*pop, *rest]``,
        optional) marks chains whose s_{t+1} is terminal (no bootstrap). Unlike :meth:`update`
        it does not call :meth:`_finish` (see :meth:`finish`). The per-step face: the values
        are not read back (no host read), a non-finite input of one chain makes that learner's
        δ and v non-finite and leaves the other learners unchanged. Runs without autograd (the
        callers that already do, e.g. the runner, pay no ``no_grad`` context per step)."""
        if torch.is_grad_enabled():
            with torch.no_grad():
                return self._step(features, next_features, reward, terminal)
        return self._step(features, next_features, reward, terminal)

    def _step(
        self,
        features: torch.Tensor,
        next_features: torch.Tensor,
        reward: torch.Tensor,
        terminal: torch.Tensor | None,
    ) -> torch.Tensor:
        buffers = self._buffers
        v = buffers["v"]
        if self.feature_map is not None:
            # φ(s_t) of a step is φ(s_{t+1}) of the one before (the same tensor, unchanged, on
            # the runner's path): map it once
            # (traced in compiled chunks: no memo, both mapped)
            traced = tracing()
            last = None if traced else self.__dict__.get("_last_next")
            if last is not None and last[0] is features and last[1] == features._version:
                features = last[2]
            else:
                features = self.feature_map(features)
            raw_next = next_features
            next_features = self.feature_map(raw_next)
            if not traced:
                self.__dict__["_last_next"] = (raw_next, raw_next._version, next_features)
        if features.dtype != v.dtype:
            features, next_features = features.to(v.dtype), next_features.to(v.dtype)
        if terminal is not None:  # V̂(terminal s_{t+1}) = 0: φ(s_{t+1}) counts as zero
            next_features = next_features * (~terminal.bool()).unsqueeze(-1).to(features.dtype)
        batch = features.shape[:-1]
        if reward.shape != batch or reward.dtype != v.dtype:
            reward = self._reward(reward.to(v.dtype), batch)
        v_view = v if features.shape == v.shape else self._v_for(features)
        delta = reward + self.gamma * (next_features * v_view).sum(-1) - (features * v_view).sum(-1)
        if self.frozen:
            return delta
        if buffers["z"].shape != features.shape:
            self._ensure_trace(batch)
        self._step_impl(features, next_features, reward, delta)
        buffers["steps"].add_(1)
        buffers["trace_steps"].add_(1)
        return delta

    def finish(self) -> None:
        """End of a batch of :meth:`step` calls (LSTD solves here unless ``solve="step"``)."""
        if not self.frozen:
            self._finish()

    @torch.no_grad()
    def update(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Consume a ``[*population, *rest, T]`` slice in time order; returns the TD errors
        ``[*population, *rest, T]`` (each with the v in force at its step).

        The TorchRL face: before anything is consumed, a missing entry, or an observation,
        next observation or reward with a NaN or infinite entry, is refused with a ValueError
        naming its key (one host read per entry and slice). :meth:`step`, the per-step face,
        reads nothing back: a non-finite input of one chain makes that learner's v non-finite
        and leaves the others unchanged."""
        check_slice(tensordict)
        obs = tensordict_entry(tensordict, self.observation_key, finite=True)
        nxt = tensordict_entry(tensordict, self.next_observation_key, finite=True)
        rew = tensordict_entry(tensordict, self.reward_key, finite=True)
        T = tensordict.batch_size[-1]
        tdim = tensordict.batch_dims - 1
        deltas = [
            self.step(
                obs.select(tdim, t),
                nxt.select(tdim, t),
                self._time_slice(rew, tensordict.batch_size, t),
            )
            for t in range(T)
        ]
        self.finish()
        if not deltas:
            return torch.zeros(tensordict.batch_size, dtype=self.v.dtype, device=self.v.device)
        return torch.stack(deltas, -1)

    @staticmethod
    def _time_slice(reward: torch.Tensor, batch: torch.Size, t: int) -> torch.Tensor:
        if reward.shape == (*batch, 1):
            return reward[..., t, :]
        return reward[..., t]

    def _step_impl(
        self,
        features: torch.Tensor,
        next_features: torch.Tensor,
        reward: torch.Tensor,
        delta: torch.Tensor,
    ) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        pass

    def _mean(self, x: torch.Tensor, ntrail: int) -> torch.Tensor:
        return mean_over_chains(x, len(self.population_shape), ntrail)


class TDLambdaValueCritic(LinearValueCritic):
    """TD(λ) with a linear value function (thesis Table 3.1, the value-function update).

    Per time step t, in the thesis's order (Table 3.1, b):

    * δ_v = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t)   (with the current v),
    * z_v := γλ_v z_v + ∇_v V̂(s_t) = γλ_v z_v + φ(s_t),
    * v := v + α_v δ_v z_v   (averaged over the chains of one learner).

    Args:
        alpha_v: learning rate α_v > 0.
        max_gain: ``None`` (the recursion above, bit for bit) or a bound on the per-step gain
            α_v·φ(s_t)ᵀz_v (a number > 0 or one per learner; ``torchrl_nsg._lms``, a deviation
            from the thesis): that learner's step is scaled down to meet it; the gains are
            recorded in ``gain_monitor``.
        Others: see :class:`LinearValueCritic`.

    Cost O(e) per step and chain.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import TDLambdaValueCritic, SigmoidPolicy
        >>> mdp = kakade_two_state()
        >>> critic = TDLambdaValueCritic(2, alpha_v=0.5, gamma=0.9, lam=0.5, population_shape=(3,))
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(3,), seed=0)  # 3 learners, one chain each
        >>> policy = SigmoidPolicy(2, population_shape=(3,), theta0=mdp.theta0)
        >>> _ = torch.manual_seed(0)
        >>> td = env.rollout(20, policy)  # a slice [3, 20]; observation = one-hot φ(s)
        >>> delta = critic.update(td)  # TD errors δ_v, one per step
        >>> delta.shape, critic.v.shape, round(critic.v[0, 0].item(), 4)
        (torch.Size([3, 20]), torch.Size([3, 2]), 2.3841)
    """

    def __init__(
        self,
        n_features: int,
        *,
        alpha_v: float,
        gamma: float,
        max_gain: float | torch.Tensor | None = None,
        **kwargs,
    ) -> None:
        super().__init__(n_features, gamma=gamma, **kwargs)
        self.alpha_v = check_positive("alpha_v", alpha_v)
        self.max_gain = check_max_gain(max_gain, self.population_shape)
        if self.max_gain is not None:
            self.gain_monitor = GainMonitor(self.max_gain, self.population_shape, self.v.dtype)

    def _step_impl(
        self,
        features: torch.Tensor,
        next_features: torch.Tensor,
        reward: torch.Tensor,
        delta: torch.Tensor,
    ) -> None:
        b = self._buffers
        z = b["z"]
        z.mul_(self.gamma * self.lam).add_(features)
        inc = delta.unsqueeze(-1) * z
        if z.ndim != b["v"].ndim:
            inc = self._mean(inc, 1)
        mon = self._modules.get("gain_monitor")
        if mon is None:
            b["v"].add_(inc, alpha=self.alpha_v)
        else:  # max_gain: α_v·|φ(s_t)ᵀz_v| ≤ max_gain (torchrl_nsg._lms)
            rate = mon.rate(self.alpha_v, features, z, len(self.population_shape))
            b["v"].add_(inc.mul_(rate.unsqueeze(-1)))  # (inc is this step's temporary)


class LSTDLambdaValueCritic(LinearValueCritic):
    """LSTD(λ) (Boyan 1999) with forgetting β on the statistics.

    Per time step t:

    * z := γλ z + φ(s_t),
    * A := βA + z (φ(s_t) − γφ(s_{t+1}))ᵀ   ``[*population, e, e]``,
    * b := βb + z r_{t+1}                      ``[*population, e]``,
    * n := βn + 1 (the effective sample count Σβᵏ, a diagnostic),

    each increment averaged over the chains of one learner. The trace itself is not forgotten
    (β only on the statistics, as docs/design.md#forgetting prescribes for all least-squares
    critics; at λ = 0 the placements coincide). β = 1 is plain LSTD(λ); β < 1 lets the
    statistics follow a changing policy.

    **Solve.** v = (A + ϱI)⁻¹ b with a fixed absolute ridge ϱ = ``ridge`` (default 1e-8). It makes
    the early statistics solvable (before every state has been visited A is singular: unvisited
    features give zero rows; their v entries then stay 0), and its influence decays like ϱ/n as
    the statistics grow (β = 1), or is ϱ(1 − β) relative with forgetting. A learner whose solve
    fails or is not finite keeps its previous v (contained to that learner). ``ridge=0`` gives the
    plain A⁻¹b.

    ``solve="update"`` (default) solves once at the end of every :meth:`update` (O(e³) per
    update, O(e²) per step); ``solve="step"`` solves after every step, so that a caller that
    reads V̂ step by step (e.g. :class:`~torchrl_nsg.objectives.NTDLoss`) sees the per-step
    algorithm whatever the slice length (O(e³) per step: only when asked for).

    Examples:
        One learner fed by four chains (their increments averaged):

        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy
        >>> mdp = kakade_two_state()
        >>> policy = SigmoidPolicy(2, theta0=mdp.theta0)
        >>> _ = torch.manual_seed(0)
        >>> td = FiniteMDPEnv.from_mdp(mdp, batch_size=(4,), seed=0).rollout(20, policy)  # [4, 20]
        >>> critic = LSTDLambdaValueCritic(2, gamma=0.9)
        >>> delta = critic.update(td)  # accumulates A, b, then solves v = (A + ϱI)⁻¹b
        >>> delta.shape, [round(v, 4) for v in critic.v.tolist()]
        (torch.Size([4, 20]), [7.8382, 7.0544])
    """

    def __init__(
        self,
        n_features: int,
        *,
        gamma: float,
        beta: float = 1.0,
        ridge: float = 1e-8,
        solve: str = "update",
        **kwargs,
    ) -> None:
        super().__init__(n_features, gamma=gamma, **kwargs)
        self.beta = check_in_range("beta", beta, 0.0, 1.0)
        self.ridge = check_positive("ridge", ridge, allow_zero=True)
        if solve not in ("update", "step"):
            raise ValueError(f"solve: must be 'update' or 'step', got {solve!r}")
        self.solve_every = solve
        e, pop, dtype = self.n_features, self.population_shape, self.v.dtype
        self.register_buffer("A", torch.zeros((*pop, e, e), dtype=dtype))
        self.register_buffer("b", torch.zeros((*pop, e), dtype=dtype))
        self.register_buffer("n", torch.zeros(pop, dtype=dtype))
        #: per learner: the last solve failed (v kept from before).
        self.register_buffer("solve_failed", torch.zeros(pop, dtype=torch.bool))

    def _step_impl(
        self,
        features: torch.Tensor,
        next_features: torch.Tensor,
        reward: torch.Tensor,
        delta: torch.Tensor,
    ) -> None:
        self.z.mul_(self.gamma * self.lam).add_(features)
        diff = features - self.gamma * next_features
        self.A.mul_(self.beta).add_(self._mean(self.z.unsqueeze(-1) * diff.unsqueeze(-2), 2))
        self.b.mul_(self.beta).add_(self._mean(self.z * reward.unsqueeze(-1), 1))
        self.n.mul_(self.beta).add_(1.0)
        if self.solve_every == "step":
            self._solve()

    def _finish(self) -> None:
        # compiled (run_online's chunks) only after a step: no int() host sync in the graph
        if self.solve_every == "update" and host_any(self.steps):
            self._solve()

    @torch.no_grad()
    def _solve(self) -> None:
        eye = torch.eye(self.n_features, dtype=self.A.dtype, device=self.A.device)
        v, info = torch.linalg.solve_ex(self.A + self.ridge * eye, self.b.unsqueeze(-1))
        v = v.squeeze(-1)
        ok = (info == 0) & torch.isfinite(v).all(-1)
        self.solve_failed.copy_(~ok)
        self.v.copy_(torch.where(ok.unsqueeze(-1), v, self.v))


def resolve_value_critic(
    actor_network,
    value_critic: LinearValueCritic | None,
    gamma: float,
    default: type[LinearValueCritic] | Callable[[int, torch.Size, torch.dtype], LinearValueCritic],
    *,
    gamma_owner: str = "the loss's gamma",
    **options,
) -> LinearValueCritic:
    """The value critic of a loss: ``value_critic`` checked against ``actor_network`` (a
    :class:`LinearValueCritic` with the policy's population shape and discount ``gamma``), or,
    when ``None``, the default one for a policy whose observation is a feature vector:
    ``default(n_features, gamma=gamma, population_shape=..., dtype=..., **options)`` for a
    critic class (the loss's own options, e.g. ``alpha_v``, ``lam``), or
    ``default(n_features, population_shape, dtype)`` for any other callable. Every refusal is a
    ValueError naming ``value_critic``.

    Examples:
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> critic = resolve_value_critic(
        ...     SigmoidPolicy(2, population_shape=(3,)), None, 0.9, TDLambdaValueCritic, alpha_v=0.1
        ... )
        >>> type(critic).__name__, critic.gamma, tuple(critic.v.shape)
        ('TDLambdaValueCritic', 0.9, (3, 2))
    """
    pop = actor_network.population_shape
    if value_critic is None:
        if len(actor_network.feature_shape) != 1:
            raise ValueError(
                "value_critic: required for policies whose observation is not a feature "
                f"vector (feature shape {actor_network.feature_shape})"
            )
        n, dtype = actor_network.feature_shape[0], actor_network.theta.dtype
        if isinstance(default, type):
            return default(n, gamma=gamma, population_shape=pop, dtype=dtype, **options)
        return default(n, pop, dtype)
    if not isinstance(value_critic, LinearValueCritic):
        raise ValueError(
            f"value_critic: expected a LinearValueCritic, got {type(value_critic).__name__}"
        )
    if value_critic.population_shape != pop:
        raise ValueError(
            f"value_critic: population shape {tuple(value_critic.population_shape)} differs "
            f"from the policy's {tuple(pop)}"
        )
    if value_critic.gamma != gamma:
        raise ValueError(
            f"value_critic: gamma {value_critic.gamma} differs from {gamma_owner} {gamma}"
        )
    return value_critic


def step_flag(tensordict: TensorDictBase, key: NestedKey, batch: torch.Size) -> torch.Tensor | None:
    """The boolean entry ``key`` (e.g. ``("next", "done")``) of a slice as ``[*batch]``, or
    ``None`` when the slice does not carry it (a continuing task). Accepts ``[*batch]`` and
    ``[*batch, 1]``; any other shape is refused naming the key."""
    flag = tensordict.get(key, None)
    if flag is None:
        return None
    if flag.shape == (*batch, 1):
        flag = flag.squeeze(-1)
    if flag.shape != batch:
        raise ValueError(
            f"{key}: expected shape {tuple(batch)} or {(*batch, 1)}, got {tuple(flag.shape)}"
        )
    return flag.bool()


def adopt_saved_shapes(module: nn.Module, state_dict, prefix: str, names) -> None:
    """Traces carry the chain shape of the run that saved them: give ``module``'s buffers
    ``names`` the saved shapes (zeros of their own dtype) before ``load_state_dict`` copies the
    values in. Call it from ``_load_from_state_dict``."""
    for name in names:
        key, current = prefix + name, getattr(module, name)
        if key in state_dict and current.shape != state_dict[key].shape:
            setattr(module, name, torch.zeros_like(state_dict[key], dtype=current.dtype))
