"""LSLSD(λ)-PG: the γ-free policy gradient estimate with the LSD critic (ch. 4.3).

With the LSD estimate ∇̂θ ln d(s) = Ωᵀφ(s) of an :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic`
the average-reward policy gradient (eq 4.1) is estimated without a discount rate as the time
average (eq 4.15, with a baseline eq 4.20)

    ∇̂R = (1/n) Σ_t β^{T-1-t} (ψ_t + Ωᵀφ(s_t)) (r_{t+1} − ρ(s_t, s_{t+1})),   n = Σ_t β^{T-1-t},

ψ_t = ∇θ ln π(a_t|s_t) the policy's score, r_{t+1} = r(s_t, a_t, s_{t+1}). Forgetting β (the
critic's) discounts old samples as in Algorithms 2/3; β = 1 is the plain average of eq 4.20.

**Baselines** (Proposition 8: any ρ(s, s') = c + g(s) − g(s') leaves the limit unchanged). Both
are linear, ρ(s, s'; υ) = υᵀx(s, s') with the pair feature x(s, s') = [φ(s) − φ(s'); 1] ∈ R^{e+1}
(the thesis's ψ(s, s'); called x here to keep ψ for the score), φ the LSD critic's basis, and are
fitted by weighted least squares with forgetting (Algorithm 3):

    X := βX + w_t x_t x_tᵀ,   y := βy + w_t x_t r_{t+1},   υ = (X + ϱI)⁻¹ y,

* ``"none"``: ρ = 0 (eq 4.15, Algorithm 2);
* ``"b"``: w_t = 1, the least-squares fit of b(s, s') = E[r | s, s'] (eq 4.24);
* ``"b_star"``: w_t = ‖ψ_t + Ω_tᵀφ(s_t)‖², the fit of the variance-optimal
  b*(s, s') = E[‖ψ + ∇ln d‖² r | s, s'] / E[‖ψ + ∇ln d‖² | s, s'] (eq 4.23), with Ω_t the critic's
  estimate right after its update with transition t (Algorithm 3's order).

The pair features never span the direction [1_e-constant part; 0] when φ is one-hot (and span at
most rank e of e + 1 for any |S| = e states), so X is singular in general: the absolute ridge ϱ
(default 1e-8, relative weight ϱ/n at β = 1) gives the minimum-norm-like υ, and ρ on every
observed pair is unaffected.

**Reading taken: plug-in estimate.** Algorithms 2/3 print an online actor update in which the
term of step t uses the Ω and υ of that step. Since the estimate is linear in Ω and in υ, we keep
the (forgotten) sufficient statistics

    a = Σ ψ_t r_{t+1} [d],  C = Σ ψ_t x_tᵀ [d, e+1],  f = Σ φ(s_t) r_{t+1} [e],
    H = Σ φ(s_t) x_tᵀ [e, e+1],  n = Σ 1,

each ``Σ`` with weights β^{T-1-t}, and evaluate the time average with the *current* Ω and υ:
∇̂R = (a − Cυ + Ωᵀ(f − Hυ))/n. This is eq 4.20 exactly (every sample weighted by its own ψ_t, φ(s_t),
r_{t+1}, x_t), but without the transient of the early, poorly conditioned Ω and υ in the average.
The weights w_t of b* do depend on Ω_t (quadratically), so they use Ω_t as Algorithm 3 does.

**Shapes and chains.** θ is ``[*pop, d]``; a slice is ``[*pop, *rest, T]``. Every chain (the
``*rest`` dims) is fed to its own LSD-critic learner (the critic's ``population_shape`` is
``(*pop, *rest)``, set by ``chain_shape``) and has its own gradient statistics; the baseline
statistics X, y are pooled over the chains of one learner (their increments averaged), and the
per-learner estimate is the mean of its chains' estimates. Steps are consumed in time order, so a
slice of T steps gives the same state as T slices of one step.

**Streaming** (docs/design.md, *Streaming losses*): the recursion is written once, as the
step body on one transition of every chain (the critic's plain-tensor
:meth:`~torchrl_nsg.modules.lsd_critic.LSDCritic.step`, then the statistics), called by
:meth:`LSLSDPGLoss.step` (the per-step runner :func:`torchrl_nsg.training.run_online`; φ mapped
per step by the critic's ``featurize_pair``) and by ``forward`` on a collected slice (φ of the
whole slice mapped in one call).
The statistics are kept fused, K = Σ β^{T-1-t} [ψ_t; φ(s_t)] [x_t; r_{t+1}]ᵀ ``[*pop, *rest,
d + e, e + 2]`` (a, f its last column, C, H the rest; only the last column for ``"none"``) and
XY = Σ β^{T-1-t} w_t x_t [x_t; r_{t+1}]ᵀ ``[*pop, e + 1, e + 2]`` (X, y), so a step is one outer
product per statistic. Ω is read (:meth:`~torchrl_nsg.modules.lsd_critic.LSDCritic.estimate`)
only where it is needed: per step for b*'s weights, per slice (:meth:`LSLSDPGLoss.end_slice`,
after every step on the runner) for the estimate.

**Any actor.** ψ_t comes from the policy's ``score``: the analytic score of a
:class:`~torchrl_nsg.modules.FinitePolicy`, or ``torch.func`` per-sample gradients of any TorchRL
``ProbabilisticActor`` (wrapped by :func:`~torchrl_nsg.modules.as_score_policy`), d its number of
learned parameters. The LSD critic's basis φ(s) is the observation on the finite MDPs, or
``lsd_feature_map(s)`` (an RBF or random-feature map of a continuous observation): the LSD
estimate Ωᵀφ(s) is linear in φ, whatever the actor. The statistics cost O((d + e)·e) per step
(K) and Ω is ``[e, d]``, so a deep actor with d in the thousands is fine. The exact reference
needs π and ψ tables and is for :class:`~torchrl_nsg.modules.FinitePolicy` only.

**Faults.** A transition with a non-finite observation, next observation, score or reward
marks its learner ``faulted`` for good: the critic is fed zeros for that chain (so its batched
solves stay finite for the others), and the learner's estimate is NaN from then on (flagged
``diverged``: zero actor step; the runner stops it). The other learners are unaffected.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential

from torchrl_nsg._tracing import host_finite
from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import LinearValueCritic, mean_over_chains
from torchrl_nsg.objectives.common import DEFAULT_FISHER_FORGETTING
from torchrl_nsg.objectives.lsd_loss import LSDStreamingLoss

__all__ = ["BASELINES", "LSLSDPGLoss", "estimate_epsilon"]

BASELINES = ("none", "b", "b_star")


class LSLSDPGLoss(LSDStreamingLoss):
    """LSLSD(λ)-PG (ch. 4.3, eq 4.15/4.20, Algorithms 2/3) as a TorchRL loss.

    ``forward(td)`` computes ψ_t from the policy (written into ``td`` under the critic's
    ``score_key``), updates the LSD critic, the baseline and the gradient statistics with the
    slice in time order (unless ``update=False``) and returns ``loss_actor = −Σ θ·∇̂R`` (∇̂R
    detached), so ``torch.optim.SGD(policy.parameters(), lr=α)`` performs θ := θ + α∇̂R. The
    per-step runner :func:`~torchrl_nsg.training.run_online` calls :meth:`step` (the same
    recursion) directly.

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.ScorePolicy` (e.g. a
            :class:`~torchrl_nsg.modules.FinitePolicy`, ``theta [*pop, d]``) or any TorchRL
            ``ProbabilisticActor`` (wrapped in an :class:`~torchrl_nsg.modules.ActorScorePolicy`:
            d = its number of learned parameters, ψ by ``torch.func``; the direction goes to
            its own parameters).
        lsd_critic: an :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic` with ``n_params = d``
            and population shape ``(*pop, *chain_shape)``; default one with ``lam``, ``beta``,
            ``sign``, the policy's dtype and the basis φ(s) = ``lsd_feature_map(s)`` (or the
            1-D observation itself).
        lsd_feature_map: the default critic's state features, a callable / ``nn.Module``
            ``observation [*, obs_dim] -> φ(s) [*, e]`` (``None``: φ(s) is the observation, as
            on the finite MDPs, whose observation is the state's feature row). Needed when the
            observation is not a feature vector, and wanted for a gymnasium observation (e.g.
            random Fourier or RBF features of CartPole's 4-dim state: the LSD is linear in φ).
            With a given ``lsd_critic``, give the map to the critic instead.
        baseline: ``"none"``, ``"b"`` (eq 4.24) or ``"b_star"`` (eq 4.23).
        lam: λ ∈ [0, 1) of the default critic.
        beta: forgetting β ∈ [0, 1] of all statistics; ``None`` takes the given critic's (1.0
            for the default critic); a value differing from the given critic's is refused.
        sign: ``"plus"`` or ``"printed"`` of the default critic (see its module docstring).
        ridge: ϱ ≥ 0 of the baseline solve υ = (X + ϱI)⁻¹y.
        chain_shape: the ``*rest`` dims of the slices (chains per learner) for the default
            critic; with a given critic they are its population shape after ``*pop``.
        P, R, features: optional exact reference (see :meth:`set_exact_reference`;
            :class:`~torchrl_nsg.modules.FinitePolicy` only, refused naming ``P`` otherwise).
        max_fisher_norm, fisher_forgetting: the Fisher-length actor step (``None``: off;
            :meth:`~torchrl_nsg.objectives.common.StreamingLoss.configure_fisher_step`).
        update: default of ``forward``'s ``update``.

    Shapes: a slice ``[*pop, *rest, T]`` with ``observation [*pop, *rest, T, *obs_shape]``,
    ``action [*pop, *rest, T, *action_shape]``, ``("next", "reward") [*pop, *rest, T, 1]``; φ
    ``[*pop, *rest, T, e]``, ψ ``[*pop, *rest, T, d]`` (written into the slice under the
    critic's ``score_key``), Ω ``[*pop, *rest, e, d]``, ∇̂R ``[*pop, d]``. ``in_keys`` are the
    four accepted keys; ``done`` is not read: the task is read as continuing (average reward).
    On an episodic env the step from the final observation to the reset one is not a
    transition of the slice, so the critic sees the chain jump there; to make the reset one more
    transition of the chain (reward of the experiment's choosing, ψ = 0), feed it through the
    per-step face (:meth:`step` with a :class:`~torchrl_nsg.objectives.common.Transition`), as
    ``torchrl_nsg/gym_learners.py`` does.

    Output keys (``out_keys``): ``loss_actor`` (scalar); per learner ``pg_estimate``
    ``[*pop, d]``, ``pg_norm`` ``[*pop]``, ``baseline_param`` υ ``[*pop, e + 1]`` (zeros for
    ``"none"``), ``diverged`` ``[*pop]`` (bool: the estimate is not finite, e.g. after a
    non-finite observation of that learner; its actor step is zero, the others are unaffected);
    with an exact reference also ``exact_gradient`` ``[*pop, d]`` and ``angle_to_exact``
    ``[*pop]`` in degrees.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, torus
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import LSLSDPGLoss
        >>> mdp = torus(3, generator=torch.Generator().manual_seed(0))
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(4,), seed=0)
        >>> policy = SigmoidPolicy(3, population_shape=(4,), theta0=mdp.theta0)
        >>> loss = LSLSDPGLoss(policy, baseline="b_star", beta=0.99)
        >>> from torchrl_nsg.training import run_online  # the per-step face
        >>> out = run_online(env, loss, steps=100, lr=0.1)
        >>> loss.direction().shape, bool(out["diverged"].any())
        (torch.Size([4, 3]), False)

        A TorchRL actor with a hidden layer, the LSD basis a fixed random-feature map of the
        observation, on a collected slice:

        >>> from tensordict.nn import TensorDictModule
        >>> from torch import nn
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl.modules import ProbabilisticActor
        >>> _ = torch.manual_seed(0)
        >>> net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2)).double()
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(net, ["observation"], ["logits"]),
        ...     in_keys=["logits"], distribution_class=torch.distributions.Categorical)
        >>> W, c = torch.randn(3, 6, dtype=torch.float64), torch.rand(6, dtype=torch.float64)
        >>> loss = LSLSDPGLoss(actor, baseline="b", lsd_feature_map=lambda s: torch.cos(s @ W + c))
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     td = FiniteMDPEnv.from_mdp(mdp, seed=0).rollout(50, actor)  # [T = 50]
        >>> out = loss(td)
        >>> out["pg_estimate"].shape, loss.lsd_critic.omega.shape  # d = 50 weights, e = 6
        (torch.Size([50]), torch.Size([6, 50]))
        >>> loss.in_keys
        ['observation', 'action', ('next', 'reward'), ('next', 'observation')]
        >>> out["loss_actor"].backward()  # −∇̂R in the actor's own .grad
        >>> net[0].weight.grad.shape
        torch.Size([8, 3])
    """

    _stat_buffer = "K"

    def __init__(
        self,
        actor_network: ScorePolicy | ProbabilisticTensorDictSequential,
        lsd_critic: LSDCritic | None = None,
        *,
        baseline: str = "none",
        lam: float = 0.0,
        beta: float | None = None,
        sign: str = "plus",
        ridge: float = 1e-8,
        chain_shape: Sequence[int] = (),
        P: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        max_fisher_norm: float | torch.Tensor | None = None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
        update: bool = True,
        lsd_feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
    ) -> None:
        super().__init__()
        has_reference = P is not None or R is not None or features is not None
        actor_network = self._score_policy(actor_network, has_reference)
        if baseline not in BASELINES:
            raise ValueError(f"baseline: must be one of {list(BASELINES)}, got {baseline!r}")
        if beta is not None:
            beta = check_in_range("beta", beta, 0.0, 1.0)
        self.ridge = check_positive("ridge", ridge, allow_zero=True)
        pop = actor_network.population_shape
        d = actor_network.n_params
        kw = self._build_lsd(
            actor_network,
            lsd_critic,
            chain_shape,
            update,
            lam=lam,
            beta=1.0 if beta is None else beta,
            sign=sign,
            feature_map=lsd_feature_map,
        )
        lsd_critic = self.lsd_critic
        if beta is not None and beta != lsd_critic.beta:  # a given critic with another β
            raise ValueError(f"beta: {beta} differs from the critic's {lsd_critic.beta}")
        self.baseline = baseline
        self.beta = lsd_critic.beta
        cpop = lsd_critic.population_shape  # (*pop, *rest)
        e = lsd_critic.n_features
        cols = e + 2 if baseline != "none" else 1
        self.register_buffer("n", torch.zeros(cpop, **kw))
        #: fused statistics Σ [ψ; φ][x; r]ᵀ (module docstring): a, f, C, H are views of it.
        self.register_buffer("K", torch.zeros(*cpop, d + e, cols, **kw))
        #: Σ w x [x; r]ᵀ pooled over a learner's chains: X, y are views of it.
        self.register_buffer("XY", torch.zeros(*pop, e + 1, e + 2, **kw))
        self.register_buffer("upsilon", torch.zeros(*pop, e + 1, **kw))
        #: the current estimate ∇̂R (after :meth:`end_slice`).
        self.register_buffer("gradient", torch.zeros(*pop, d, **kw))
        self._finish_lsd(P, R, features, max_fisher_norm, fisher_forgetting)

    # ----- views of the fused statistics --------------------------------------------------------
    @property
    def a(self) -> torch.Tensor:
        """Σ ψ_t r_{t+1} ``[*pop, *rest, d]``."""
        return self.K[..., : self.actor_network.n_params, -1]

    @property
    def f(self) -> torch.Tensor:
        """Σ φ(s_t) r_{t+1} ``[*pop, *rest, e]``."""
        return self.K[..., self.actor_network.n_params :, -1]

    @property
    def C(self) -> torch.Tensor:
        """Σ ψ_t x_tᵀ ``[*pop, *rest, d, e + 1]`` (zeros for ``"none"``)."""
        if self.baseline == "none":
            return self.K.new_zeros(
                (*self.K.shape[:-2], self.actor_network.n_params, self.XY.shape[-2])
            )
        return self.K[..., : self.actor_network.n_params, :-1]

    @property
    def H(self) -> torch.Tensor:
        """Σ φ(s_t) x_tᵀ ``[*pop, *rest, e, e + 1]`` (zeros for ``"none"``)."""
        e = self.lsd_critic.n_features
        if self.baseline == "none":
            return self.K.new_zeros((*self.K.shape[:-2], e, e + 1))
        return self.K[..., self.actor_network.n_params :, :-1]

    @property
    def X(self) -> torch.Tensor:
        """Σ w_t x_t x_tᵀ ``[*pop, e + 1, e + 1]``."""
        return self.XY[..., :-1]

    @property
    def y(self) -> torch.Tensor:
        """Σ w_t x_t r_{t+1} ``[*pop, e + 1]``."""
        return self.XY[..., -1]

    # ------------------------------------------------------------------------------------------
    def exact_gradient(self) -> torch.Tensor | None:
        """∇R ``[*pop, d]`` of the attached reference with the current θ (``None`` if none)."""
        return None if self._reference is None else self._reference.gradient()

    # ----- the recursion (one transition; both faces call it) ---------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """The shared checks and caches (:meth:`LSDStreamingLoss.prepare`) and the baseline
        solve's ridge ϱI."""
        super().prepare(chains)
        k = self.XY.shape[-2]
        self.__dict__["_ridge_eye"] = self.ridge * torch.eye(
            k, dtype=self.K.dtype, device=self.K.device
        )

    def _advance(
        self, phi: torch.Tensor, phin: torch.Tensor, psi: torch.Tensor, r: torch.Tensor
    ) -> None:
        """Eq 4.20's statistics (Algorithm 3's order) for one transition of every chain (the
        step body of both faces): the critic's step with (φ(s_t), φ(s_{t+1}), ψ_t), then, for
        b*, w_t = ‖ψ_t + Ω_tᵀφ(s_t)‖² with Ω_t after that step, and S := βS + inc_t for K (and
        XY). ``phi``, ``phin`` = φ(s_t), φ(s_{t+1}) ``[*cpop, e]`` (mapped, in the statistics'
        dtype), ``psi [*cpop, d]``, ``r [*cpop]``."""
        dt = self._dt
        psi, r = psi.to(dt), r.to(dt)
        b = self._buffers
        use_b = self.baseline != "none"
        u = torch.cat([psi, phi], -1)  # [*cpop, d + e]
        if use_b:
            v = torch.cat([phi - phin, self._ones, r.unsqueeze(-1)], -1)  # [x; r]
            inc = u.unsqueeze(-1) * v.unsqueeze(-2)
            chk = inc.sum()
        else:
            inc = (u * r.unsqueeze(-1)).unsqueeze(-1)
            chk = inc.sum() + phin.sum()
        # a sum is finite only if every term is (an overflowing sum only takes the slow path;
        # traced: always the masked containment, the same numbers when every entry is finite)
        if not host_finite(chk):
            cphi, cphin, cpsi = self._contain(phi, phin, psi, r)
        else:
            cphi, cphin, cpsi = phi, phin, psi
        critic = self._critic
        critic.step(cphi, cphin, cpsi)
        n, K = b["n"], b["K"]
        if self._beta_mul is not None:
            n.mul_(self._beta_mul)
            K.mul_(self._beta_mul)
        n.add_(1.0)
        K.add_(inc)
        if use_b:
            x = v[..., :-1]
            if self.baseline == "b_star":
                om = critic.estimate()  # Ω_t after transition t
                g = psi + (phi.unsqueeze(-2) @ om).squeeze(-2)
                x = g.pow(2).sum(-1, keepdim=True) * x
            incx = x.unsqueeze(-1) * v.unsqueeze(-2)
            if self._nrest:  # X, y: the increments of one learner's chains are averaged
                incx = mean_over_chains(incx, self._npop, 2)
            XY = b["XY"]
            if self._beta_mul is not None:
                XY.mul_(self._beta_mul)
            XY.add_(incx)
        b["steps"].add_(1)

    def end_slice(self) -> None:
        """The baseline solve υ = (X + ϱI)⁻¹y (``"b"``, ``"b_star"``) and the estimate ∇̂R with
        the critic's current Ω (read here, once per slice)."""
        if self.baseline != "none":
            self._solve()
        self._estimate(self._buffers["gradient"])

    def direction(self) -> torch.Tensor:
        """∇̂R ``[*pop, d]`` (as of the last :meth:`end_slice`)."""
        return self._buffers["gradient"]

    def _solve(self) -> None:
        b = self._buffers
        XY = b["XY"]
        X, y = XY[..., :-1], XY[..., -1:]
        eye = self.__dict__.get("_ridge_eye")
        if eye is None:
            k = X.shape[-1]
            eye = self.ridge * torch.eye(k, dtype=X.dtype, device=X.device)
        u, info = torch.linalg.solve_ex(X + eye, y)
        # a failed factorization gives NaN (a non-finite solution stays non-finite)
        b["upsilon"].copy_(u.squeeze(-1).masked_fill_(info.ne(0).unsqueeze(-1), math.nan))

    def estimate(self) -> torch.Tensor:
        """∇̂R ``[*pop, d]`` from the current statistics, Ω and υ (zeros before any data; NaN
        for a faulted learner)."""
        return self._estimate(None)

    def _estimate(self, out: torch.Tensor | None) -> torch.Tensor:
        """:meth:`estimate`, written into ``out`` when given (``end_slice``: after a step, so
        every count n ≥ 1)."""
        cache = self.__dict__
        b = self._buffers
        critic = cache.get("_critic") or self.lsd_critic
        npop = len(self.actor_network.population_shape)
        nrest = len(critic.population_shape) - npop
        d = b["gradient"].shape[-1]
        om = critic.estimate()  # [*pop, *rest, e, d]
        K = b["K"]
        if self.baseline == "none":
            t = K[..., -1]
        else:
            ups = b["upsilon"]
            u = ups.reshape(*ups.shape[:npop], *([1] * nrest), -1, 1) if nrest else ups[..., None]
            t = K[..., -1] - (K[..., :-1] @ u).squeeze(-1)  # [a − Cυ; f − Hυ]
        num = t[..., :d] + (t[..., d:].unsqueeze(-2) @ om).squeeze(-2)
        n = b["n"].unsqueeze(-1)
        if out is not None and not nrest:  # n ≥ 1
            g = torch.div(num, n, out=out)
        else:
            per_chain = torch.where(n > 0, num / n.clamp_min(torch.finfo(n.dtype).tiny), 0.0)
            g = mean_over_chains(per_chain, npop, 1)
        if self._any_faulted():
            g = torch.where(b["faulted"].unsqueeze(-1), math.nan, g)
        if out is not None and g is not out:
            out.copy_(g)
        return g

    # ----- the TorchRL face ----------------------------------------------------------------------
    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        g = self.direction().detach().clone()
        out = {"pg_estimate": g, "pg_norm": g.norm(dim=-1), "baseline_param": self.upsilon.clone()}
        out.update(self._reference_outputs(g))
        return out

    def extra_repr(self) -> str:
        return f"baseline={self.baseline!r}, beta={self.beta}, ridge={self.ridge}"


@torch.no_grad()
def estimate_epsilon(
    tensordict: TensorDictBase,
    actor_network: ScorePolicy,
    lsd_critic: LSDCritic,
    value_critic: LinearValueCritic,
) -> torch.Tensor:
    """Sample estimate of Lemma 1's ε(γ) (eq 2.11) ``[*pop]`` from a slice ``[*pop, *rest, T]``.

    ε(γ) = ‖(1 − γ) Σ_s d(s) ∇ln d(s) V_γ(s)‖ / ‖Σ_{s,a} d π ψ Q_γ‖ (as
    :func:`torchrl_nsg.exact.discounted` defines it), with the time averages

        numerator:   (1 − γ) mean_t Ωᵀφ(s_t) V̂(s_t),
        denominator: mean_t ψ_t (r_{t+1} + γV̂(s_{t+1}) − V̂(s_t)),

    V̂ = ``value_critic`` (its γ), Ωᵀφ = ``lsd_critic`` (both as they stand: train them first).
    In the denominator Q_γ(s_t, a_t) is sampled as r_{t+1} + γV̂(s_{t+1}) and V̂(s_t) is
    subtracted as a baseline (Σ_a πψ = 0). The critic's and policy's population shape must be
    the leading dims; the LSD critic's population is ``(*pop, *rest)``.
    """
    obs = tensordict.get("observation")
    nxt = tensordict.get(("next", "observation"))
    rew = tensordict.get(("next", "reward"))
    bs = tensordict.batch_size
    if rew.shape == (*bs, 1):
        rew = rew.squeeze(-1)
    dtype = lsd_critic.omega.dtype
    gamma = value_critic.gamma
    psi = actor_network.score(obs, tensordict.get("action")).to(dtype)
    delta = value_critic.td_error(obs, nxt, rew).to(dtype)
    v = value_critic.value(obs).to(dtype)
    lsd = lsd_critic.lsd(obs.to(dtype))  # [*cpop, T, d]
    npop = len(actor_network.population_shape)
    lsd_term = (1.0 - gamma) * mean_over_chains(lsd * v.unsqueeze(-1), npop, 1)
    biased = mean_over_chains(psi * delta.unsqueeze(-1), npop, 1)
    return lsd_term.norm(dim=-1) / biased.norm(dim=-1)
