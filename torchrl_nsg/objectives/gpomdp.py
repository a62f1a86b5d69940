"""GPOMDP (Baxter & Bartlett 2001): the online biased policy-gradient estimate, a thesis comparator.

The thesis compares LSLSD-PG with GPOMDP using a state-value baseline estimated by LSTD(0)
(ch. 4.4.2, fig 4.3–4.5: "GPOMDP:V(s)"). Per time step t, with ψ_t = ∇θ ln π(a_t|s_t) and the
reward r_{t+1} earned on s_t → s_{t+1}:

1. z := γz + ψ_t                                    (score trace, γ ∈ [0, 1]),
2. δ_t = r_{t+1}                                     (``baseline=None``, the original), or
   δ_t = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t)              (``baseline="value"``, V̂ before its update),
3. n := ρn + 1,  Δ := Δ + (z δ_t − Δ)/n              (ρ = 1: n = t + 1, the running mean of
   Baxter & Bartlett; ρ < 1 forgets, Δ = Σρᵏ z δ / Σρᵏ).

**Limit.** For a fixed policy, Δ → E[z_t r_{t+1}] = Σ_s d(s) Σ_a π ψ Q_γ(s, a) = ∇^γR, the
biased gradient of eq 2.10 (``exact.discounted(..., gamma=γ)["biased_gradient"]``);
∇^γR → ∇R as γ → 1 (Lemma 1; the variance grows like 1/(1 − γ)).

**Reading of the baseline taken here** (docs/design.md): the trace z_t = Σ_k γᵏψ_{t−k} holds earlier
actions that influenced s_t, so z_t(r_{t+1} − V(s_t)) is biased. The TD form with the same
discount as the trace is unbiased for *any* V: in stationarity
E[z_t(γV(s_{t+1}) − V(s_t))] = E[(z_{t+1} − ψ_{t+1})V(s_{t+1})] − E[z_tV(s_t)] = −E[ψ_tV(s_t)] = 0.
So the value critic must discount with the trace's γ (checked); a good V̂ only lowers the variance.
The default critic is LSTD(0) (:class:`~torchrl_nsg.modules.LSTDLambdaValueCritic`, λ = 0,
``solve="step"`` so that every step sees the per-step algorithm's V̂ whatever the slice length;
O(e³) per step, e the feature count — small on the thesis's tasks; pass
``LSTDLambdaValueCritic(..., solve="update")`` for O(e²) per step, which then uses the V̂ of the
previous slice within a slice).

**Names.** ``gamma`` is Baxter & Bartlett's trace discount (their β; it plays the role of the
discount rate γ of eq 2.10, hence the name shared with the discounted losses); the forgetting of
the running mean is ``mean_forgetting`` ρ, as in ``NSGLoss``. The previous names ``beta`` and
``forgetting`` are deprecated aliases for one release (``beta`` is the forgetting of statistics
in every other loss, see docs/design.md, *Argument names*).

**Streaming** (docs/design.md, *Streaming state*): the recursion is written once, as
:meth:`GPOMDPLoss.step` on one transition of every chain; ``forward`` on a collected slice and
the per-step runner :func:`torchrl_nsg.training.run_online` both call it.

**Shapes.** θ and Δ are ``[*population, d]``; a slice is ``[*population, *rest, T]``: ``*rest``
are chains of one learner, each with its own trace z ``[*population, *rest, d]``; the per-step
increments z δ are averaged over the chains (one chain: exactly the per-step algorithm).
"""

from __future__ import annotations

import torch

from torchrl_nsg._validation import UNSET, check_in_range, renamed
from torchrl_nsg.modules.actor_adapter import as_score_policy
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import (
    LinearValueCritic,
    LSTDLambdaValueCritic,
    mean_over_chains,
    resolve_value_critic,
)
from torchrl_nsg.objectives._exact_reference import ExactReferenceHooks
from torchrl_nsg.objectives.common import DEFAULT_FISHER_FORGETTING, StreamingLoss, Transition

__all__ = ["BASELINES", "GPOMDPLoss"]

BASELINES = (None, "value")


class GPOMDPLoss(ExactReferenceHooks, StreamingLoss):
    """GPOMDP's online estimate Δ of ∇^γR (eq 2.10) as a TorchRL loss.

    ``forward(td)`` consumes the slice in time order (unless ``update=False``) and returns
    ``loss_actor = −Σ θ·Δ`` (Δ detached), so ``torch.optim.SGD(policy.parameters(), lr=α)``
    performs θ := θ + αΔ.

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.ScorePolicy` with ``theta [*pop, d]``.
        value_critic: the baseline's :class:`~torchrl_nsg.modules.value_critic.LinearValueCritic`
            (population shape of the policy, the same ``gamma``); default LSTD(0) on the
            observation (1-D feature policies). Must be ``None`` with ``baseline=None``.
        gamma: trace discount γ ∈ [0, 1] (Baxter & Bartlett's β; γ < 1 with a value baseline:
            the critic's γ).
        baseline: ``None`` (original GPOMDP) or ``"value"`` (TD-error baseline, see module doc).
        mean_forgetting: ρ ∈ (0, 1] of the running mean Δ.
        max_fisher_norm, fisher_forgetting: the Fisher-length actor step (``None``: off;
            :meth:`~torchrl_nsg.objectives.common.StreamingLoss.configure_fisher_step`).
        update: default of ``forward``'s ``update``.
        beta, forgetting: deprecated aliases of ``gamma`` and ``mean_forgetting`` (they warn;
            removed in the next release).

    Keys read (``tensor_keys``, :class:`~torchrl_nsg.objectives.common.StreamingLoss`):
    ``observation``, ``action``, ``reward``, ``next_observation`` (``done`` and ``terminated``
    are accepted and not used: a continuing task).

    Output keys: ``loss_actor`` (scalar); per learner ``gradient_estimate`` Δ ``[*pop, d]``,
    ``gradient_norm`` ``[*pop]``, ``diverged`` ``[*pop]`` (Δ not finite: that learner's actor
    step is zero, the others are unaffected), ``exact_gradient`` ``[*pop, d]`` and
    ``angle_to_exact`` ``[*pop]`` (degrees), only after :meth:`set_exact_reference`.

    Examples:
        The three-state MDP of tables 3.5/3.6 (rewards on states, φ(S3) = [1, 10]), four
        learners, on the per-step face (θ := θ + αΔ after each step) and on a slice:

        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, three_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import GPOMDPLoss
        >>> mdp = three_state()
        >>> policy = SigmoidPolicy(2, population_shape=(4,))  # θ0 = 0
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(4,), seed=0)
        >>> loss = GPOMDPLoss(policy, gamma=0.9)  # value baseline: an LSTD(0) critic
        >>> from torchrl_nsg.training import run_online
        >>> g = torch.Generator().manual_seed(1)
        >>> rec = run_online(
        ...     env, loss, steps=100, lr=0.1, generator=g, record={"theta": lambda: policy.theta}
        ... )
        >>> rec["theta"].shape, rec["diverged"].tolist()  # θ before every step and after the last
        (torch.Size([101, 4, 2]), [False, False, False, False])
        >>> _ = torch.manual_seed(0)
        >>> out = loss(env.rollout(3, policy))  # a 3-step slice [4, 3]
        >>> out["gradient_estimate"].shape
        torch.Size([4, 2])
    """

    def __init__(
        self,
        actor_network: ScorePolicy,
        value_critic: LinearValueCritic | None = None,
        *,
        gamma: float = 0.9,
        baseline: str | None = "value",
        mean_forgetting: float = 1.0,
        max_fisher_norm: float | torch.Tensor | None = None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
        update: bool = True,
        beta: float | object = UNSET,
        forgetting: float | object = UNSET,
    ) -> None:
        super().__init__()
        owner = type(self).__name__
        gamma = renamed(owner, "beta", "gamma", beta, gamma, 0.9)
        mean_forgetting = renamed(
            owner, "forgetting", "mean_forgetting", forgetting, mean_forgetting, 1.0
        )
        if baseline not in BASELINES:
            raise ValueError(f"baseline: must be one of {list(BASELINES)}, got {baseline!r}")
        self.gamma = check_in_range("gamma", gamma, 0.0, 1.0)
        self.mean_forgetting = check_in_range(
            "mean_forgetting", mean_forgetting, 0.0, 1.0, low_inclusive=False
        )
        actor_network = as_score_policy(actor_network)
        pop = actor_network.population_shape
        if baseline is None:
            if value_critic is not None:
                raise ValueError("value_critic: must be None with baseline=None")
        else:
            if self.gamma >= 1.0:
                raise ValueError(
                    f"gamma: must be < 1 with a value baseline (the critic's gamma), got {gamma!r}"
                )
            value_critic = resolve_value_critic(
                actor_network,
                value_critic,
                self.gamma,
                LSTDLambdaValueCritic,
                lam=0.0,
                solve="step",
                gamma_owner="gamma (the TD-error baseline is unbiased only with the trace's "
                "discount)",
            )
        self.actor_network = actor_network
        self.value_critic = value_critic
        self.baseline = baseline
        self.update_default = bool(update)
        d, dtype = actor_network.n_params, actor_network.theta.dtype
        #: Δ ``[*pop, d]``.
        self.register_buffer("estimate", torch.zeros((*pop, d), dtype=dtype))
        #: traces z ``[*pop, *rest, d]`` (chain dims fixed by the first slice).
        self.register_buffer("z", torch.zeros((*pop, d), dtype=dtype))
        #: effective sample count n = Σρᵏ.
        self.register_buffer("n", torch.zeros((), dtype=dtype))
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        self.configure_fisher_step(max_fisher_norm, fisher_forgetting)

    #: the trace buffers a checkpoint may resize (the chain dims of the slice that saved it)
    _traces = ("z",)

    # ----- the recursion (one transition; both faces call it) ---------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """Shape the trace for chains ``[*pop, *rest]`` (checked against the population) and
        cache the critic and the no-op flags γ = 1, ρ = 1 (once, not per step)."""
        pop = self.actor_network.population_shape
        if chains[: len(pop)] != pop:
            raise ValueError(
                f"{self.tensor_keys.observation}: batch shape {tuple(chains)} must start with "
                f"the population shape {tuple(pop)}"
            )
        self._ensure_trace("z", chains, self.estimate.shape[-1], self.estimate)
        # plain attributes: LossModule's __getattr__ costs more than a small tensor op per step
        d = self.__dict__
        d["_critic"] = self.value_critic
        d["_npop"] = len(self.actor_network.population_shape)
        d["_nrest"] = len(chains) - d["_npop"]
        d["_beta_mul"] = None if self.gamma == 1.0 else self.gamma
        d["_rho_mul"] = None if self.mean_forgetting == 1.0 else self.mean_forgetting

    def step(self, transition: Transition) -> None:
        """Steps 1–3 of the module docstring (Baxter & Bartlett's GPOMDP, the comparator of
        ch. 4.4.2) for one transition of every chain. Call :meth:`prepare` first (``forward``
        and the runner do). The task is read as continuing: ``done`` and ``terminated`` are not
        used (the trace runs on, as in Baxter & Bartlett's infinite-horizon estimator)."""
        b = self._buffers
        z = b["z"]
        if self._beta_mul is not None:
            z.mul_(self._beta_mul)
        z.add_(transition.score)
        if self._critic is None:
            delta = transition.reward
        else:
            delta = self._critic.step(
                transition.observation, transition.next_observation, transition.reward
            )
        inc = z * delta.unsqueeze(-1)
        if self._nrest:
            inc = mean_over_chains(inc, self._npop, 1)
        n, est = b["n"], b["estimate"]
        if self._rho_mul is not None:
            n.mul_(self._rho_mul)
        n.add_(1.0)
        est.add_(inc.sub_(est).div_(n))
        b["steps"].add_(1)

    def end_slice(self) -> None:
        """The critic's end of batch (LSTD's solve with ``solve="update"``)."""
        if self._critic is not None:
            self._critic.finish()

    def direction(self) -> torch.Tensor:
        """Δ ``[*pop, d]``."""
        return self._buffers["estimate"]

    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        est = self.estimate.detach().clone()
        out = {"gradient_estimate": est, "gradient_norm": est.norm(dim=-1)}
        out.update(self._reference_outputs(est))
        return out
