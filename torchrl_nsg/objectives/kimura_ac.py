"""Kimura & Kobayashi's (1998) actor-critic: the ordinary policy gradient with a policy trace.

The comparator of the thesis's figs 3.3, 3.7 and 3.11 ("Kimura's method", "AC"): a TD(λ_v) value
critic V̂ supplies the TD error, and the policy keeps its own eligibility trace of the scores.
Per time step t, with ψ_t = ∇θ ln π(a_t|s_t):

1. δ_v = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t)   (the critic's v before its update),
2. z := γλ z + ψ_t,
3. critic update (TD(λ_v): z_v := γλ_v z_v + φ(s_t), v := v + α_v δ_v z_v),
4. θ := θ + α_θ δ_v z.

**Exact limit of the direction** (held policy, stationary chain). With z_t = Σ_{k≥0} (γλ)^k ψ_{t−k}
and stationarity, E{δ_t z_t} = Σ_{k≥0} (γλ)^k E{ψ_t δ_{t+k}}. Write δ̄(s) = E{δ_t | s_t = s} =
Σ_a π(a|s) Q̂(s, a) − V̂(s), Q̂(s, a) = r̄(s, a) + γ Σ_{s'} p(s'|s, a) V̂(s'). The k = 0 term is
Σ_{s,a} dπ(s) π(a|s) ψ(s, a) (Q̂(s, a) − V̂(s)); for k ≥ 1,
E{δ_{t+k} | s_{t+1}} = (P_π^{k−1} δ̄)(s_{t+1}), and Σ_{k≥1} (γλ)^k P_π^{k−1} = γλ (I − γλP_π)⁻¹.
Hence

    g(V̂, λ) = Σ_{s,a} dπ(s) π(a|s) ψ(s, a) [Q̂(s, a) − V̂(s) + γλ Σ_{s'} p(s'|s, a) u(s')],
    u = (I − γλ P_π)⁻¹ δ̄.

Two special cases give the discounted ("biased") gradient ∇^γR = Σ dπ ψ Q_γ of eq 2.10
(``exact.discounted(...)["biased_gradient"]``): (i) the exact V̂ = V_γ, for any λ (then δ̄ ≡ 0 and
Q̂ = Q_γ; the V_γ(s) term drops out since Σ_a π ψ = 0); (ii) λ = 1, for any V̂ (the sum telescopes,
Σ_k γ^k δ_{t+k} = Σ_k γ^k r_{t+k+1} − V̂(s_t), and V̂(s_t) is a baseline). :func:`exact_direction`
computes g(V̂, λ) for finite MDPs.

**Streaming and batching** (docs/design.md, *Streaming state*). The recursion above is written
once, as :meth:`KimuraACLoss.step` on one transition of every chain; the TorchRL face
(``forward`` on a slice ``[*pop, *rest, T]``) and the per-step runner
(:func:`torchrl_nsg.training.run_online`) both call it. ``*rest`` are chains of one learner,
each with its own trace; the per-step direction g_t = δ_v z is averaged over them. ``forward``
returns ``loss_actor = −Σ θ·ḡ`` with ḡ the mean of the per-step directions of the slice
(detached), so ``SGD(lr=α_θ)`` on T = 1 slices is step 4 exactly (and the runner, which ends a
slice after every step, moves θ along g_t); with larger T it applies the slice's average
direction once. ``pg_estimate`` is the running mean of the per-step directions since
:meth:`KimuraACLoss.reset_estimate`, the quantity that tends to g(V̂, λ). A chain whose trace
becomes non-finite makes every later direction of its learner non-finite, so that learner is
flagged ``diverged`` (zero actor step) and the others are unaffected.

**Shapes.** θ ``[*pop, d]``, z ``[*pop, *rest, d]``, outputs per learner ``[*pop, ...]``.
"""

from __future__ import annotations

import math

import torch

from torchrl_nsg._tracing import host_any
from torchrl_nsg._validation import check_in_range, check_positive, per_learner, per_learner_view
from torchrl_nsg.modules.actor_adapter import as_score_policy
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import (
    LinearValueCritic,
    TDLambdaValueCritic,
    mean_over_chains,
    resolve_value_critic,
)
from torchrl_nsg.objectives.common import DEFAULT_FISHER_FORGETTING, StreamingLoss, Transition

__all__ = ["KimuraACLoss", "exact_direction"]


def exact_direction(
    P: torch.Tensor,
    R: torch.Tensor,
    pi: torch.Tensor,
    score: torch.Tensor,
    gamma: float,
    value: torch.Tensor,
    lam: float,
) -> torch.Tensor:
    """Stationary limit g(V̂, λ) ``[..., d]`` of Kimura's direction E{δ_v z} (module docstring).

    ``P, R [..., S, A, S]``, ``pi [..., S, A]``, ``score [..., S, A, d]``, ``value`` V̂
    ``[..., S]`` (held fixed), ``gamma`` ∈ [0, 1), ``lam`` ∈ [0, 1].
    """
    from torchrl_nsg.exact import expected_reward, policy_chain, stationary_distribution

    gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
    lam = check_in_range("lam", lam, 0.0, 1.0)
    P_pi = policy_chain(P, pi)
    d = stationary_distribution(P_pi)
    q = expected_reward(P, R) + gamma * torch.einsum("...sat,...t->...sa", P, value)
    delta_bar = (pi * q).sum(-1) - value
    eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
    u = torch.linalg.solve(eye - gamma * lam * P_pi, delta_bar.unsqueeze(-1)).squeeze(-1)
    target = q - value.unsqueeze(-1) + gamma * lam * torch.einsum("...sat,...t->...sa", P, u)
    return torch.einsum("...s,...sa,...san,...sa->...n", d, pi, score, target)


class KimuraACLoss(StreamingLoss):
    """Kimura & Kobayashi's actor-critic (module docstring) as a TorchRL loss.

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.ScorePolicy` ``theta [*population, d]``.
        value_critic: a :class:`~torchrl_nsg.modules.value_critic.LinearValueCritic` with the
            policy's population shape and the same γ; default a
            :class:`~torchrl_nsg.modules.TDLambdaValueCritic` on the observation (1-D feature
            policies only) with ``lam_v``, ``alpha_v``.
        gamma: discount rate γ ∈ [0, 1).
        lam: decay λ ∈ [0, 1] of the policy trace z; one number, or one value per learner (a
            sequence or tensor ``[*population]``: a λ sweep as one population, fig 3.3).
        lam_v, alpha_v: of the default critic (λ_v ∈ [0, 1], α_v > 0).
        max_gain: the default critic's gain bound (``None``: TD(λ) as printed; see
            :class:`~torchrl_nsg.modules.TDLambdaValueCritic`); a critic passed in keeps its own.
            The actor's recursion θ += α_θδ_v z is no regression and has no gain to bound.
        max_fisher_norm, fisher_forgetting: the Fisher-length actor step (``None``: off;
            :meth:`~torchrl_nsg.objectives.common.StreamingLoss.configure_fisher_step`).
        update: default of ``forward``'s ``update``.

    Keys read (``tensor_keys``, :class:`~torchrl_nsg.objectives.common.StreamingLoss`):
    ``observation``, ``action``, ``reward``, ``next_observation``, ``done`` (optional: the
    chain's traces z and z_v are reset after the step), ``terminated`` (optional: no bootstrap).

    Output keys: ``loss_actor`` (scalar); per learner ``direction`` ḡ (the slice's mean δ_v z)
    ``[*pop, d]``, ``pg_estimate`` (running mean since :meth:`reset_estimate`) ``[*pop, d]``,
    ``td_error`` mean δ_v of the slice ``[*pop]`` (NaN when nothing was consumed), ``diverged``
    ``[*pop]`` (the direction is not finite: that learner's actor step is zero). The last
    slice's ḡ is also :meth:`direction` ``()``.

    Examples:
        Three learners with two chains each (every chain has its own traces; a learner's
        direction is the mean over its chains):

        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import KimuraACLoss
        >>> mdp = kakade_two_state()
        >>> policy = SigmoidPolicy(2, population_shape=(3,), theta0=mdp.theta0)
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(3, 2), seed=0)  # [learners, chains]
        >>> _ = torch.manual_seed(0)
        >>> out = KimuraACLoss(policy, gamma=0.9, lam=0.9)(env.rollout(5, policy))  # [3, 2, 5]
        >>> out["direction"].shape, out["td_error"].shape, round(out["loss_actor"].item(), 4)
        (torch.Size([3, 2]), torch.Size([3]), -1.2152)
    """

    def __init__(
        self,
        actor_network: ScorePolicy,
        value_critic: LinearValueCritic | None = None,
        *,
        gamma: float = 0.9,
        lam: float = 0.9,
        lam_v: float = 0.0,
        alpha_v: float = 0.05,
        max_gain: float | torch.Tensor | None = None,
        max_fisher_norm: float | torch.Tensor | None = None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
        update: bool = True,
    ) -> None:
        super().__init__()
        self.gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
        actor_network = as_score_policy(actor_network)
        self.lam = per_learner("lam", lam, 0.0, 1.0, actor_network.population_shape)
        lam_v = check_in_range("lam_v", lam_v, 0.0, 1.0)
        alpha_v = check_positive("alpha_v", alpha_v)
        pop = actor_network.population_shape
        value_critic = resolve_value_critic(
            actor_network,
            value_critic,
            self.gamma,
            TDLambdaValueCritic,
            alpha_v=alpha_v,
            lam=lam_v,
            max_gain=max_gain,
        )
        self.actor_network = actor_network
        self.value_critic = value_critic
        self.update_default = bool(update)
        d = actor_network.n_params
        dtype = actor_network.theta.dtype
        #: policy traces ``[*pop, *rest, d]`` (chain dims fixed by the first slice).
        self.register_buffer("z", torch.zeros((*pop, d), dtype=dtype))
        #: the last slice's mean direction (depends on the slicing: not in ``state_dict``).
        self.register_buffer(
            "slice_direction", torch.zeros((*pop, d), dtype=dtype), persistent=False
        )
        self.register_buffer("direction_sum", torch.zeros((*pop, d), dtype=dtype))
        # an integer count: torch 2.13's compiled graphs drop in-place writes to 0-d float64
        # inputs (torchrl_nsg._compiled, *0-d float64 state*)
        self.register_buffer("direction_count", torch.zeros((), dtype=torch.long))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        #: steps consumed in the current slice (plain attribute: no Module.__setattr__ per step)
        self.__dict__["_slice_steps"] = 0
        self.configure_fisher_step(max_fisher_norm, fisher_forgetting)

    def reset_estimate(self) -> None:
        """Restart the running mean ``pg_estimate``."""
        self.direction_sum.zero_()
        self.direction_count.zero_()

    #: the trace buffers a checkpoint may resize (the chain dims of the slice that saved it)
    _traces = ("z",)

    # ----- the recursion (one transition; both faces call it) ---------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """Shape the policy trace for chains ``[*pop, *rest]`` and precompute the per-learner
        view of γλ for that shape (once, not per step)."""
        self._ensure_trace("z", chains, self.z.shape[-1], self.z)
        # plain attributes: LossModule's __getattr__ costs more than a small tensor op per step
        self.__dict__["_critic"] = self.value_critic
        self.__dict__["_slice_steps"] = 0
        npop = len(self.actor_network.population_shape)
        key = (len(chains) - npop, self.z.dtype)
        if self.__dict__.get("_views_for") == key:
            return
        self.__dict__["_npop"] = npop
        self.__dict__["_nrest"] = key[0]
        self.__dict__["_gl"] = per_learner_view(self.gamma * self.lam, npop, len(chains) + 1)
        self.__dict__["_views_for"] = key

    def step(self, transition: Transition) -> torch.Tensor:
        """Steps 1–3 of the module docstring (Kimura & Kobayashi 1998; the β = 0 case of
        Table 3.1, ch. 3.2.4) for one transition of every chain, and the direction
        g_t = δ_v z (mean over the chains) added to the slice's and the running sums; returns
        δ_v ``[*pop, *rest]``. Call :meth:`prepare` first (``forward`` and the runner do)."""
        b = self._buffers
        delta_v = self._critic.step(
            transition.observation,
            transition.next_observation,
            transition.reward,
            transition.terminated,
        )
        z = b["z"]
        z.mul_(self._gl).add_(transition.score)
        if self._nrest:
            g = mean_over_chains(delta_v.unsqueeze(-1) * z, self._npop, 1)
            if self._slice_steps == 0:
                b["slice_direction"].copy_(g)
            else:
                b["slice_direction"].add_(g)
        elif self._slice_steps == 0:  # one chain, first step of the slice (the runner's T = 1)
            g = torch.mul(delta_v.unsqueeze(-1), z, out=b["slice_direction"])
        else:
            g = delta_v.unsqueeze(-1) * z
            b["slice_direction"].add_(g)
        self.__dict__["_slice_steps"] += 1
        b["direction_sum"].add_(g)
        b["direction_count"].add_(1)
        done = transition.done
        # traced (compiled chunks) without the host read: multiplying by 1 changes nothing
        if done is not None and host_any(done):
            z.mul_((~done).unsqueeze(-1).to(z.dtype))
            self._critic.reset_traces(done)
        b["steps"].add_(1)
        return delta_v

    def end_slice(self) -> None:
        """The critic's end of batch and ḡ = the mean of the slice's per-step directions."""
        self._critic.finish()
        n = self._slice_steps
        if n > 1:
            self._buffers["slice_direction"].div_(n)
        self.__dict__["_slice_steps"] = 0

    def direction(self) -> torch.Tensor:
        """ḡ ``[*pop, d]``, the last slice's mean direction (g_t itself for T = 1)."""
        return self._buffers["slice_direction"]

    def estimate(self) -> torch.Tensor:
        """Running mean of δ_v z since :meth:`reset_estimate`, ``[*pop, d]`` (NaN before any
        step)."""
        if float(self.direction_count) == 0.0:
            return torch.full_like(self.direction_sum, math.nan)
        return self.direction_sum / self.direction_count

    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        pop = self.actor_network.population_shape
        if step_outputs:
            td_err = torch.stack(step_outputs, -1).flatten(len(pop)).mean(-1)
        else:
            td_err = torch.full(pop, math.nan, dtype=self.z.dtype, device=self.z.device)
        return {
            "direction": self.slice_direction.detach().clone(),
            "pg_estimate": self.estimate(),
            "td_error": td_err,
        }
