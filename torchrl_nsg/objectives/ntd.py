"""NTD: Kakade's natural policy gradient estimated by regressing TD errors on the score (ch. 3.2).

The compatible function f(s, a; w) = wᵀψ(s, a), ψ = ∇θ ln π(a|s), is fitted to the TD error
δ_v = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t) of a value critic V̂ with an eligibility trace of the scores
(Table 3.1; appendix 2.6, Algorithm 2). With the exact V_γ the fit converges to Kakade's NPG of the
discounted (biased) gradient, ŵ → F̄_a⁻¹∇^γR (eq 2.10, eq 3.3, Theorem 1); with λ_w = 1 an
erroneous V̂ leaves it unbiased (Theorem 2).

**Reading of Table 3.1 taken here** (the printed table has ``zw := γλw ww + ∇θ ln π(a|s)``, read
as z_w := γλ_w z_w + ψ_t). Per time step t, with ψ_t = ∇θ ln π(a_t|s_t) and
ψ_{t+1} = ∇θ ln π(a_{t+1}|s_{t+1}) the score of the *next* state's action:

1. w := βw                                        (forgetting, β ∈ [0, 1]),
2. δ_v = r_{t+1} + γV̂(s_{t+1}) − V̂(s_t)          (critic's v before its update),
3. δ_w = δ_v − wᵀψ_t + ι wᵀψ_{t+1}                (w after the forgetting of step 1),
4. z_w := γλ_w z_w + ψ_t,
5. critic update (TD(λ_v) by default: z_v := γλ_v z_v + φ(s_t), v := v + α_v δ_v z_v),
6. w := w + α_w δ_w z_w.

``estimator="least_squares"`` is Algorithm 2 (appendix 2.6) with forgetting:
z := γλ_w z + ψ_t, A := βA + z(ψ_t − ιψ_{t+1})ᵀ, b := βb + z δ_v, and ŵ = (A + ϱI)⁻¹b solved
once per :meth:`NTDLoss.forward` (O(d³) per call, O(d²) per step). Algorithm 2 prints
``b := b + z(r_t + γV̂(s_{t+1}) − V̂(s_t))``; with the thesis's time convention (r_{t+1} earned
on s_t → s_{t+1}, Table 3.1 and Algorithm 1) this is δ_v as above. β = 1 is Algorithm 2 as
printed; β here forgets the statistics A, b (not ŵ).

**ψ_{t+1} across slices.** A collected slice holds (s_t, a_t) per row; ψ_{t+1} of its last row
is the first row of the next slice. The ι-terms are therefore applied one step late, at the start
of the next step, where they enter exactly as in the per-step algorithm (for the gradient
estimator the pending correction α_w ι (βw_t)ᵀψ_{t+1} z_t is kept as ``pending`` [*pop, d]; for
the least-squares one, −ι z_t ψ_{t+1}ᵀ is added to A before the next forgetting). So slices of any
length T, including T = 1, give the same state; the ŵ after a slice lacks only the last step's
ι-term (nothing at all for ι = 0, the thesis's setting in every experiment).

**Step-size normalization** (ch. 3.2.5, pendulum): ``normalize_step=True`` uses
α_w = α̃_w / E‖ψ‖ with E‖ψ‖ the running mean of ‖ψ_t‖ over the steps seen so far (forgotten at
rate ``norm_forgetting``: m = Σρᵏ‖ψ_{t−k}‖ / Σρᵏ; ρ = 1 is the plain mean), including the
current step.

**Episodes.** When the slice carries ``("next", "done")`` (the pendulum's 20 s episodes), the
traces of a chain whose episode ended after step t (z_w, the critic's z_v and, in subclasses,
their own traces) are zeroed after that step, so no credit crosses into the next episode. The
TD error of that step still bootstraps from V̂(s_{t+1}) (the episode end of a time limit is a
truncation; with ``("next", "terminated")`` set the bootstrap term is dropped). A pending
ι-term of that step is dropped with the trace (its ψ_{t+1} belongs to the next episode).
Without the key the task is continuing and nothing is reset.

**Policies.** Any :class:`~torchrl_nsg.modules.ScorePolicy`: the linear finite-MDP policies or
the pendulum's Gaussian MLP (ψ over all its weights, d = ``n_params``); a policy whose
observation is not a feature vector needs an explicit ``value_critic`` (e.g. with a
``feature_map``).

**Shapes.** θ and ŵ are ``[*population, d]``; a slice is ``[*population, *rest, T]`` (see
:mod:`torchrl_nsg.modules.value_critic`: ``*rest`` are chains of one learner, each with its own
traces; per-step increments are averaged over them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_nsg._validation import check_in_range, check_positive, per_learner, per_learner_view
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import (
    LinearValueCritic,
    TDLambdaValueCritic,
    adopt_saved_shapes,
    mean_over_chains,
    resolve_value_critic,
    step_flag,
)

__all__ = ["ESTIMATORS", "NTDLoss"]

ESTIMATORS = ("gradient", "least_squares")


class NTDLoss(LossModule):
    """NTD estimate ŵ of Kakade's NPG (Table 3.1 / Algorithm 2) as a TorchRL loss.

    ``forward(td)`` consumes the slice (updating the critic and ŵ in time order, unless
    ``update=False``) and returns ``loss_actor = −Σ θ·ŵ`` (ŵ detached), so that
    ``torch.optim.SGD(policy.parameters(), lr=α_θ)`` performs Table 3.1's actor update
    θ := θ + α_θ ŵ.

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.ScorePolicy`, ``theta [*population, d]``;
            ψ is ``actor_network.score(td["observation"], td["action"])``.
        value_critic: a :class:`~torchrl_nsg.modules.value_critic.LinearValueCritic` with the
            policy's population shape and the same γ; default a
            :class:`~torchrl_nsg.modules.TDLambdaValueCritic` on the observation (1-D feature
            policies only) with ``lam_v``, ``alpha_v``.
        gamma: discount rate γ ∈ [0, 1).
        lam_w: eligibility decay λ_w ∈ [0, 1] of the score trace.
        beta: forgetting rate β ∈ [0, 1] (of ŵ for ``"gradient"``, of A, b for
            ``"least_squares"``).
        iota: ι (finite real; the thesis recommends [0, γλ_w] and uses 0).
        alpha_w: α_w > 0 (α̃_w when ``normalize_step``); unused by ``"least_squares"``.
        lam_v, alpha_v: of the default critic (λ_v ∈ [0, 1], α_v > 0).
        estimator: ``"gradient"`` (Table 3.1) or ``"least_squares"`` (Algorithm 2).
        ridge: ϱ ≥ 0 of the least-squares solve ŵ = (A + ϱI)⁻¹b (default 1e-8, absolute: it
            makes the early, singular statistics solvable and its relative weight decays like
            ϱ/n with n steps at β = 1; a learner whose solve fails keeps its previous ŵ).
        normalize_step, norm_forgetting: see the module docstring (ρ ∈ (0, 1]).

    ``lam_w``, ``beta`` and ``alpha_w`` may each be one number for all learners or one value per
    learner (a sequence or tensor broadcastable to ``[*population]``, each checked): a
    hyper-parameter sweep then runs as one population (fig 3.3's β, fig 3.8's λ_w and α̃_w).
        update: default of ``forward``'s ``update``.

    Output keys: ``loss_actor`` (scalar); per learner ``npg_estimate`` ŵ ``[*pop, d]``,
    ``npg_norm`` ‖ŵ‖ ``[*pop]``, ``td_error`` mean δ_v over the slice ``[*pop]`` (NaN when
    nothing was consumed), ``step_size`` the α_w of the last step ``[*pop]``, ``diverged``
    ``[*pop]`` (bool: ŵ is not finite; that learner's actor step is zero, the others are
    unaffected — every recursion is per learner).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by ``forward``.

        Attributes:
            observation: φ(s_t), ``[*pop, *rest, T, n]``.
            action: a_t, ``[*pop, *rest, T]``.
            reward: r_{t+1}, ``[*pop, *rest, T, 1]``.
            next_observation: φ(s_{t+1}).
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

    def __init__(
        self,
        actor_network: ScorePolicy,
        value_critic: LinearValueCritic | None = None,
        *,
        gamma: float = 0.9,
        lam_w: float = 0.0,
        beta: float = 1.0,
        iota: float = 0.0,
        alpha_w: float = 0.1,
        lam_v: float = 0.0,
        alpha_v: float = 0.05,
        estimator: str = "gradient",
        ridge: float = 1e-8,
        normalize_step: bool = False,
        norm_forgetting: float = 1.0,
        update: bool = True,
    ) -> None:
        super().__init__()
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator: must be one of {list(ESTIMATORS)}, got {estimator!r}")
        self.gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
        if not isinstance(actor_network, ScorePolicy):
            raise ValueError(
                f"actor_network: expected a ScorePolicy, got {type(actor_network).__name__}"
            )
        pop = actor_network.population_shape
        self.lam_w = per_learner("lam_w", lam_w, 0.0, 1.0, pop)
        self.beta = per_learner("beta", beta, 0.0, 1.0, pop)
        try:
            self.iota = float(iota)
        except (TypeError, ValueError):
            raise ValueError(f"iota: expected a finite number, got {iota!r}") from None
        if not math.isfinite(self.iota):
            raise ValueError(f"iota: expected a finite number, got {iota!r}")
        self.alpha_w = per_learner(
            "alpha_w", alpha_w, 0.0, math.inf, pop, low_inclusive=False, high_inclusive=False
        )
        lam_v = check_in_range("lam_v", lam_v, 0.0, 1.0)
        alpha_v = check_positive("alpha_v", alpha_v)
        self.ridge = check_positive("ridge", ridge, allow_zero=True)
        self.norm_forgetting = check_in_range(
            "norm_forgetting", norm_forgetting, 0.0, 1.0, low_inclusive=False
        )
        value_critic = resolve_value_critic(
            actor_network,
            value_critic,
            self.gamma,
            lambda n, pop, dtype: TDLambdaValueCritic(
                n, alpha_v=alpha_v, gamma=self.gamma, lam=lam_v, population_shape=pop, dtype=dtype
            ),
        )
        self.actor_network = actor_network
        self.value_critic = value_critic
        self.estimator = estimator
        self.normalize_step = bool(normalize_step)
        self.update_default = bool(update)
        d = actor_network.n_params
        dtype = actor_network.theta.dtype
        self.register_buffer("w", torch.zeros((*pop, d), dtype=dtype))
        #: score traces ``[*pop, *rest, d]`` (chain dims fixed by the first slice).
        self.register_buffer("z_w", torch.zeros((*pop, d), dtype=dtype))
        #: gradient estimator: α_w ι βw_t of the last step, whose ι-term awaits ψ_{t+1}.
        self.register_buffer("pending", torch.zeros((*pop, d), dtype=dtype))
        self.register_buffer("psi_norm_sum", torch.zeros(pop, dtype=dtype))
        self.register_buffer("psi_norm_count", torch.zeros(pop, dtype=dtype))
        self.register_buffer(
            "step_size", torch.as_tensor(self.alpha_w, dtype=dtype).expand(pop).clone()
        )
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))
        if estimator == "least_squares":
            self.register_buffer("A", torch.zeros((*pop, d, d), dtype=dtype))
            self.register_buffer("b", torch.zeros((*pop, d), dtype=dtype))
            self.register_buffer("solve_failed", torch.zeros(pop, dtype=torch.bool))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the keys are read directly from ``tensor_keys``."""

    def _load_from_state_dict(self, state_dict, prefix: str, *args, **kwargs) -> None:
        adopt_saved_shapes(self, state_dict, prefix, ("z_w",))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _ensure_trace(self, batch: torch.Size) -> None:
        want = (*batch, self.w.shape[-1])
        if self.z_w.shape == want:
            return
        if int(self.steps) != 0:
            raise ValueError(
                f"{self.tensor_keys.observation}: the chain shape changed from "
                f"{tuple(self.z_w.shape[:-1])} to {tuple(batch)} after {int(self.steps)} steps"
            )
        self.z_w = torch.zeros(want, dtype=self.w.dtype, device=self.w.device)

    def _mean(self, x: torch.Tensor, ntrail: int) -> torch.Tensor:
        return mean_over_chains(x, len(self.actor_network.population_shape), ntrail)

    @torch.no_grad()
    def _consume(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Run the per-step recursions over the slice; returns δ_v ``[*pop, *rest, T]``."""
        keys = self.tensor_keys
        if tensordict.batch_dims < 1:
            raise ValueError(
                "tensordict: expected batch dims [*population, *rest, T] with a time dim last, "
                f"got batch size {tuple(tensordict.batch_size)}"
            )
        policy, critic = self.actor_network, self.value_critic
        dtype = self.w.dtype
        obs = tensordict.get(keys.observation)
        nxt = tensordict.get(keys.next_observation)
        rew = tensordict.get(keys.reward)
        psi = policy.score(obs, tensordict.get(keys.action)).to(dtype)  # [*pop, *rest, T, d]
        batch = psi.shape[:-2]
        self._ensure_trace(batch)
        T = psi.shape[-2]
        gl = per_learner_view(self.gamma * self.lam_w, len(policy.population_shape), len(batch) + 1)
        done = step_flag(tensordict, keys.done, tensordict.batch_size)
        term = step_flag(tensordict, keys.terminated, tensordict.batch_size)
        deltas = []
        tdim = len(batch)  # the time dim of every entry
        for t in range(T):
            psi_t = psi[..., t, :]
            obs_t, nxt_t = obs.select(tdim, t), nxt.select(tdim, t)
            term_t = None if term is None else term.select(tdim, t)
            delta_v = critic.step(obs_t, nxt_t, rew.select(tdim, t), term_t)
            deltas.append(delta_v)
            if self.estimator == "gradient":
                self._gradient_step(psi_t, delta_v, gl, obs_t, nxt_t)
            else:
                self._least_squares_step(psi_t, delta_v, gl, obs_t, nxt_t)
            if done is not None:
                self._reset_chains(done.select(tdim, t))
            self.steps += 1
        critic.finish()
        if self.estimator == "least_squares" and T > 0:
            self._solve()
        if not deltas:
            return torch.zeros(tensordict.batch_size, dtype=dtype, device=self.w.device)
        return torch.stack(deltas, -1)

    def _reset_chains(self, mask: torch.Tensor) -> None:
        """Zero the traces of the chains ``mask [*pop, *rest]`` whose episode ended."""
        if bool(mask.any()):
            self.z_w.mul_((~mask).unsqueeze(-1).to(self.z_w.dtype))
            self.value_critic.reset_traces(mask)

    def _step_size(self, psi_t: torch.Tensor) -> torch.Tensor:
        if not self.normalize_step:
            return self.step_size.copy_(torch.as_tensor(self.alpha_w, dtype=self.w.dtype))
        rho = self.norm_forgetting
        self.psi_norm_sum.mul_(rho).add_(self._mean(psi_t.norm(dim=-1), 0))
        self.psi_norm_count.mul_(rho).add_(1.0)
        m = self.psi_norm_sum / self.psi_norm_count
        alpha = torch.where(m > 0, self.alpha_w / m.clamp_min(torch.finfo(m.dtype).tiny), 0.0)
        self.step_size.copy_(alpha)
        return self.step_size

    def _gradient_step(
        self,
        psi_t: torch.Tensor,
        delta_v: torch.Tensor,
        gl: float | torch.Tensor,
        obs_t: torch.Tensor | None = None,
        next_obs_t: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Table 3.1, critic update of w (steps 1, 3, 4, 6 of the module docstring); returns
        δ_w ``[*pop, *rest]``. ``obs_t``/``next_obs_t`` (the step's features, unused here) are
        the hook of subclasses such as extended NTD."""
        npop = len(self.actor_network.population_shape)
        w_view = self.w.reshape(*self.w.shape[:-1], *([1] * (psi_t.ndim - 1 - npop)), -1)
        if self.iota != 0.0:
            # the ι-term of the previous step: α ι (βw_{t-1})ᵀψ_t z_{t-1} (z_w is still z_{t-1})
            p_view = self.pending.reshape(w_view.shape)
            self.w.add_(self._mean(self.z_w * (psi_t * p_view).sum(-1, keepdim=True), 1))
        self.w.mul_(per_learner_view(self.beta, npop, npop + 1))
        delta_w = delta_v - (psi_t * w_view).sum(-1)
        self.z_w.mul_(gl).add_(psi_t)
        alpha = self._step_size(psi_t)
        if self.iota != 0.0:
            self.pending.copy_((alpha * self.iota).unsqueeze(-1) * self.w)
        self.w.add_(alpha.unsqueeze(-1) * self._mean(delta_w.unsqueeze(-1) * self.z_w, 1))
        return delta_w

    def _least_squares_step(
        self,
        psi_t: torch.Tensor,
        delta_v: torch.Tensor,
        gl: float | torch.Tensor,
        obs_t: torch.Tensor | None = None,
        next_obs_t: torch.Tensor | None = None,
    ) -> None:
        """Algorithm 2 (appendix 2.6) with forgetting β on A, b."""
        if self.iota != 0.0:
            # complete the previous step's row: A_{t-1} gets −ι z_{t-1} ψ_tᵀ before forgetting
            self.A.sub_(self.iota * self._mean(self.z_w.unsqueeze(-1) * psi_t.unsqueeze(-2), 2))
        npop = len(self.actor_network.population_shape)
        beta = per_learner_view(self.beta, npop, npop + 2)
        self.z_w.mul_(gl).add_(psi_t)
        self.A.mul_(beta).add_(self._mean(self.z_w.unsqueeze(-1) * psi_t.unsqueeze(-2), 2))
        self.b.mul_(per_learner_view(self.beta, npop, npop + 1)).add_(
            self._mean(self.z_w * delta_v.unsqueeze(-1), 1)
        )

    def _solve(self) -> None:
        d = self.w.shape[-1]
        eye = torch.eye(d, dtype=self.A.dtype, device=self.A.device)
        w, info = torch.linalg.solve_ex(self.A + self.ridge * eye, self.b.unsqueeze(-1))
        w = w.squeeze(-1)
        ok = (info == 0) & torch.isfinite(w).all(-1)
        self.solve_failed.copy_(~ok)
        self.w.copy_(torch.where(ok.unsqueeze(-1), w, self.w))

    def forward(self, tensordict: TensorDictBase, update: bool | None = None) -> TensorDict:
        """Consume ``tensordict`` (unless ``update=False``) and return the loss (see the class
        docstring)."""
        update = self.update_default if update is None else bool(update)
        pop = self.actor_network.population_shape
        if update:
            delta = self._consume(tensordict)
            npop = len(pop)
            td_err = (
                delta.flatten(npop).mean(-1) if delta.numel() else delta.new_full(pop, math.nan)
            )
        else:
            td_err = torch.full(pop, math.nan, dtype=self.w.dtype, device=self.w.device)
        w = self.w.detach().clone()
        diverged = ~torch.isfinite(w).all(-1)
        step = torch.where(diverged.unsqueeze(-1), torch.zeros_like(w), w)
        theta = self.actor_network.theta
        return TensorDict(
            {
                "loss_actor": -(theta * step).sum(),
                "npg_estimate": w,
                "npg_norm": w.norm(dim=-1),
                "diverged": diverged,
                "td_error": td_err,
                "step_size": self.step_size.clone(),
            },
            batch_size=[],
        )
