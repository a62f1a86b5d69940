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

import torch

from torchrl_nsg._lms import GainMonitor, check_max_gain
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

__all__ = ["ESTIMATORS", "NTDLoss"]

ESTIMATORS = ("gradient", "least_squares")


class NTDLoss(StreamingLoss):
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
        max_gain: ``None`` (Table 3.1 as printed, bit for bit) or a bound on the per-step gain
            α_w·ψ_tᵀz_w of the ŵ recursion (a number > 0 or one per learner): the step of that
            learner at that step is scaled down to meet it (normalised LMS,
            ``torchrl_nsg._lms``; a deviation from the thesis, whose α̃_w/E‖ψ‖ bounds only the
            mean gain). It bounds the default critic's TD(λ) recursion as well (α_v·φᵀz_v);
            a critic passed in keeps its own ``max_gain``. Gradient estimator only.
        max_fisher_norm, fisher_forgetting: the Fisher-length actor step (``None``: off;
            :meth:`~torchrl_nsg.objectives.common.StreamingLoss.configure_fisher_step`).

    ``lam_w``, ``beta`` and ``alpha_w`` may each be one number for all learners or one value per
    learner (a sequence or tensor broadcastable to ``[*population]``, each checked): a
    hyper-parameter sweep then runs as one population (fig 3.3's β, fig 3.8's λ_w and α̃_w).
        update: default of ``forward``'s ``update``.

    Output keys: ``loss_actor`` (scalar); per learner ``npg_estimate`` ŵ ``[*pop, d]``,
    ``npg_norm`` ‖ŵ‖ ``[*pop]``, ``td_error`` mean δ_v over the slice ``[*pop]`` (NaN when
    nothing was consumed), ``step_size`` the α_w of the last step ``[*pop]``, ``diverged``
    ``[*pop]`` (bool: ŵ is not finite; that learner's actor step is zero, the others are
    unaffected — every recursion is per learner). With ``max_gain``: ``gain`` (the last
    step's uncapped α_w·|ψᵀz_w|), ``gain_peak`` (its maximum since
    :meth:`~torchrl_nsg.objectives.common.StreamingLoss.reset_gain_diagnostics`) and
    ``capped_share`` ``[*pop]``, and ``critic_*`` the same for the default critic; with
    ``max_fisher_norm``: ``fisher_norm`` ‖ŵ‖_F̂ and ``fisher_scale``.

    Examples:
        Three learners on Kakade's two-state MDP (fig 3.2), one TorchRL step on a 2-step slice:

        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, kakade_two_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NTDLoss
        >>> mdp = kakade_two_state()
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(3,), seed=0)  # 3 learners, one chain each
        >>> policy = SigmoidPolicy(2, population_shape=(3,), theta0=mdp.theta0)
        >>> _ = torch.manual_seed(0)
        >>> td = env.rollout(2, policy)  # a 2-step slice [3, 2]
        >>> loss = NTDLoss(policy, gamma=0.9, alpha_w=0.1)
        >>> out = loss(td)
        >>> out["npg_estimate"].shape, round(out["loss_actor"].item(), 4)
        (torch.Size([3, 2]), -0.1103)
        >>> out["loss_actor"].backward()
        >>> torch.optim.SGD(policy.parameters(), lr=0.1).step()  # θ := θ + α_θ ŵ
        >>> [round(x, 4) for x in policy.theta[1].tolist()]  # θ0 = [1.4, -2.2]
        [1.4039, -2.2]
    """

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
        max_gain: float | torch.Tensor | None = None,
        max_fisher_norm: float | torch.Tensor | None = None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
        update: bool = True,
    ) -> None:
        super().__init__()
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator: must be one of {list(ESTIMATORS)}, got {estimator!r}")
        self.gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
        actor_network = as_score_policy(actor_network)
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
        self.max_gain = check_max_gain(max_gain, pop)
        self.ridge = check_positive("ridge", ridge, allow_zero=True)
        self.norm_forgetting = check_in_range(
            "norm_forgetting", norm_forgetting, 0.0, 1.0, low_inclusive=False
        )
        value_critic = resolve_value_critic(
            actor_network,
            value_critic,
            self.gamma,
            TDLambdaValueCritic,
            alpha_v=alpha_v,
            lam=lam_v,
            max_gain=self.max_gain,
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
        if self.max_gain is not None and estimator == "gradient":
            #: the bounded gain of the ŵ recursion (torchrl_nsg._lms), only when asked for
            self.gain_monitor = GainMonitor(self.max_gain, pop, dtype)
        self.configure_fisher_step(max_fisher_norm, fisher_forgetting)

    def _mean(self, x: torch.Tensor, ntrail: int) -> torch.Tensor:
        return mean_over_chains(x, len(self.actor_network.population_shape), ntrail)

    #: the trace buffers a checkpoint may resize (the chain dims of the slice that saved it)
    _traces = ("z_w",)

    # ----- the recursion (one transition; both faces call it) ---------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """Shape the score trace for chains ``[*pop, *rest]`` and precompute the per-learner
        views of γλ_w and β for that shape (once, not per step)."""
        self._ensure_trace("z_w", chains, self.w.shape[-1], self.w)
        # plain attribute: LossModule's __getattr__ costs more than a small tensor op per step
        self.__dict__["_critic"] = self.value_critic
        self.__dict__["_w_gain"] = self._modules.get("gain_monitor")
        npop = len(self.actor_network.population_shape)
        nrest = len(chains) - npop
        key = (nrest, self.z_w.dtype)
        if getattr(self, "_views_for", None) == key:
            return
        self._npop = npop
        self._gl = per_learner_view(self.gamma * self.lam_w, npop, len(chains) + 1)
        # β = 1 (a float) needs no multiplication at all
        unit = not torch.is_tensor(self.beta) and self.beta == 1.0
        self._beta_w = None if unit else per_learner_view(self.beta, npop, npop + 1)
        self._beta_A = per_learner_view(self.beta, npop, npop + 2)
        self._alpha_const = None
        if not self.normalize_step:
            self.step_size.copy_(torch.as_tensor(self.alpha_w, dtype=self.w.dtype))
            if not torch.is_tensor(self.alpha_w):
                self._alpha_const = float(self.alpha_w)
        self._views_for = key

    def step(self, transition: Transition) -> torch.Tensor:
        """Table 3.1 (or Algorithm 2) for one transition of every chain; returns δ_v
        ``[*pop, *rest]``. Call :meth:`prepare` first (``forward`` and the runner do)."""
        obs_t, nxt_t, psi_t = transition.observation, transition.next_observation, transition.score
        delta_v = self._critic.step(obs_t, nxt_t, transition.reward, transition.terminated)
        if self.estimator == "gradient":
            self._gradient_step(psi_t, delta_v, self._gl, obs_t, nxt_t)
        else:
            self._least_squares_step(psi_t, delta_v, self._gl, obs_t, nxt_t)
        if transition.done is not None:
            self._reset_chains(transition.done)
        self._buffers["steps"].add_(1)
        return delta_v

    def end_slice(self) -> None:
        """The critic's end of batch (LSTD's solve) and, for ``"least_squares"``, the solve
        ŵ = (A + ϱI)⁻¹b."""
        self._critic.finish()
        # compiled (run_online's chunks) only after a step: no int() host sync in the graph
        if self.estimator == "least_squares" and host_any(self.steps):
            self._solve()

    def direction(self) -> torch.Tensor:
        """ŵ ``[*pop, d]``."""
        return self._buffers["w"]  # not LossModule's __getattr__: called every step

    def _reset_chains(self, mask: torch.Tensor) -> None:
        """Zero the traces of the chains ``mask [*pop, *rest]`` whose episode ended (traced
        into compiled chunks without the host read: multiplying by 1 changes nothing)."""
        if host_any(mask):
            self.z_w.mul_((~mask).unsqueeze(-1).to(self.z_w.dtype))
            self.value_critic.reset_traces(mask)

    def _step_size(self, psi_t: torch.Tensor) -> torch.Tensor:
        if not self.normalize_step:
            return self.step_size  # α_w, set by prepare()
        rho, b = self.norm_forgetting, self._buffers
        total, count, step_size = b["psi_norm_sum"], b["psi_norm_count"], b["step_size"]
        norm = torch.linalg.vector_norm(psi_t, dim=-1)
        if rho != 1.0:
            total.mul_(rho)
            count.mul_(rho)
        total.add_(self._mean(norm, 0))
        count.add_(1.0)
        m = total / count
        alpha = torch.where(m > 0, self.alpha_w / m.clamp_min(torch.finfo(m.dtype).tiny), 0.0)
        step_size.copy_(alpha)
        return step_size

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
        b = self._buffers
        w, z = b["w"], b["z_w"]
        nrest = psi_t.ndim - 1 - self._npop
        w_view = w if nrest == 0 else w.reshape(*w.shape[:-1], *([1] * nrest), -1)
        if self.iota != 0.0:
            # the ι-term of the previous step: α ι (βw_{t-1})ᵀψ_t z_{t-1} (z_w is still z_{t-1})
            p_view = b["pending"].reshape(w_view.shape)
            w.add_(self._mean(z * (psi_t * p_view).sum(-1, keepdim=True), 1))
        if self._beta_w is not None:
            w.mul_(self._beta_w)
        delta_w = delta_v - (psi_t * w_view).sum(-1)
        z.mul_(gl).add_(psi_t)
        inc = delta_w.unsqueeze(-1) * z
        if nrest:
            inc = self._mean(inc, 1)
        mon = self.__dict__["_w_gain"]
        if self._alpha_const is not None and mon is None:  # one α_w for all learners
            if self.iota != 0.0:
                b["pending"].copy_(w).mul_(self._alpha_const * self.iota)
            w.add_(inc, alpha=self._alpha_const)
        else:
            # (the buffer itself without normalize_step: _step_size's lookup costs per step)
            alpha = self._step_size(psi_t) if self.normalize_step else b["step_size"]
            if mon is not None:  # max_gain: α_w·|ψ_tᵀz_w| ≤ max_gain (torchrl_nsg._lms)
                alpha = mon.rate(alpha, psi_t, z, self._npop)
            if self.iota != 0.0:
                b["pending"].copy_((alpha * self.iota).unsqueeze(-1) * w)
            w.add_(inc.mul_(alpha.unsqueeze(-1)))  # (inc is this step's temporary)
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
        self.z_w.mul_(gl).add_(psi_t)
        self.A.mul_(self._beta_A if self._beta_w is not None else 1.0).add_(
            self._mean(self.z_w.unsqueeze(-1) * psi_t.unsqueeze(-2), 2)
        )
        self.b.mul_(self._beta_w if self._beta_w is not None else 1.0).add_(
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

    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        pop = self.actor_network.population_shape
        if step_outputs:
            delta = torch.stack(step_outputs, -1)
            td_err = delta.flatten(len(pop)).mean(-1)
        else:
            td_err = torch.full(pop, math.nan, dtype=self.w.dtype, device=self.w.device)
        w = self.w.detach().clone()
        return {
            "npg_estimate": w,
            "npg_norm": w.norm(dim=-1),
            "td_error": td_err,
            "step_size": self.step_size.clone(),
        }
