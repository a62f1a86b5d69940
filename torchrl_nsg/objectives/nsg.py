"""Model-free NSG: the natural gradient on F_sa by regressing rewards (ch. 5.3, Theorem 3).

Theorem 3 (eq 5.12–5.14): the least-squares weight of the immediate reward r_{t+1} on the basis
φθ(s, a) = ∇θ ln(dπ(s)πθ(a|s)) = ψ(s, a) + ∇θ ln dπ(s) (eq 5.13), ψ = ∇θ ln π(a|s), is the NSG
F_sa⁻¹∇R with F_sa = E[φφᵀ] = F_s + F̄_a (eq 5.4; the cross terms E[ψ∇ln dᵀ] vanish because
Σ_a π(a|s)ψ(s, a) = 0). The thesis evaluates it only with the exact model (ch. 5.5); here ∇ln d
is replaced by the estimate Ωᵀx(s) of an :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic`
(LSLSD(λ), ch. 4.2), x(s) the critic's basis, which makes the estimate model-free.

**Interpolated metric** (ch. 4.5 proposes G(θ) = E[ψψᵀ + ι ∇ln d ∇ln dᵀ], ι ∈ [0, 1]). With
L = ∇ln d and the *sampled* bases

    φ_t = ψ_t + L̂(s_t),    φ_ι,t = ψ_t + √ι L̂(s_t),    L̂(s) = Ωᵀx(s),

the moment equations used are

    E[φ_ι φ_ιᵀ] w = E[φ (r − R)],

whose left matrix is G_ι = F̄_a + ι F_s for *any* L̂ that depends on the state only (the cross
terms ψL̂ᵀ have zero mean given s), and whose right side is ∇R (eq 2.8 with a baseline: E[φ] = 0
under dπ, since Σ_a πψ = 0 and Σ_s d ∇ln d = 0). ι = 1 is Theorem 3's regression (NSG, F_sa⁻¹∇R),
ι = 0 is Kakade's metric F̄_a with the *average-reward* gradient ∇R on the right (F̄_a⁻¹∇R,
``exact.analyze(...)["kakade_npg"]``), in between the ch. 4.5 metric. Using φ_ι φ_ιᵀ (rank one)
rather than ψψᵀ + ι L̂L̂ᵀ keeps ι = 1 the ordinary least-squares fit of Theorem 3, whose error
does not contain the zero-mean cross terms at first order.

**Centering** (reading taken): the reward is centered by the running average R̂ rather than
fitting a constant regressor. Since E[φ] = 0 exactly, subtracting R changes neither the limit
with the exact LSD nor the metric, but (i) it removes the bias R·E[L̂] that an LSD estimate with a
non-zero d-mean would add (LSLSD enforces Σ d L̂ = 0 only in the limit), and (ii) it removes the
variance of the large mean reward multiplied by φ. A constant regressor [φ; 1] would also center
φ by its sample mean — zero in the limit — at the price of a (d + 1)-dimensional system that no
longer separates the two halves of G_ι.

**Baseline** ``baseline="b"`` (least squares only; Proposition 8 carried over): any
ρ(s, s') = c + g(s) − g(s') leaves E[φ(r − ρ)] = ∇R unchanged (E[φ] = 0, and the g-terms cancel
under the stationary chain exactly as in eq 4.20), so the reward may be replaced by r − ρ. As
LSLSD-PG's ``"b"`` (eq 4.24), ρ = υᵀp(s, s') with the pair feature p = [x(s) − x(s'); 1] ∈ R^{e+1}
(x the critic's basis), υ = (X + ϱI)⁻¹y the forgotten least-squares fit of r (X = Σppᵀ,
y = Σp r, pooled over a learner's chains; ``ridge`` ϱ as there). The statistics Σψpᵀ [d, e+1]
and Σxpᵀ [e, e+1] give b = Σφ(r − υᵀp) with the current υ and Ω. The constant entry of p plays
the role of R̂; ``baseline="mean"`` (default) is the centering above.

**Estimators.**

* ``"least_squares"`` (plug-in, as :mod:`~torchrl_nsg.objectives.lslsd_pg`). Every chain keeps
  the forgotten (weights β^{T−1−t}) sums ``n = Σ1``, ``s_r = Σ r``, ``s_ψ = Σψ``, ``s_x = Σx``,
  ``s_ψr = Σψ r``, ``s_xr = Σ x r``, ``S_ψψ = Σψψᵀ``, ``S_xψ = Σ xψᵀ``, ``S_xx = Σ xxᵀ``
  (O(d² + e² + ed) per step). At each forward, with the critic's *current* Ω and R̂ = s_r/n,

      A = S_ψψ + √ι (ΩᵀS_xψ + S_xψᵀΩ) + ι ΩᵀS_xxΩ = Σ φ_ι φ_ιᵀ,
      b = s_ψr − R̂ s_ψ + Ωᵀ(s_xr − R̂ s_x)       = Σ φ (r − R̂),

  averaged over the chains of a learner and divided by n; ŵ = Ā⁺b̄ is solved with a symmetric
  Jacobi scaling (D = diag(Ā)^{-1/2}, solve DĀD, so that an ill-conditioning that is only a
  column scaling — rare states of a saturated policy — costs no accuracy) and an eigenvalue cutoff
  ``rcond`` relative to the largest eigenvalue of the scaled matrix (default 1e-12: eigh resolves
  eigenvalues to ~d·1e-16·λ_max, so three orders of margin above rounding noise; early,
  rank-deficient statistics give the minimum-norm solution, no data gives ŵ = 0). This is the
  forgotten-average regression with every sample's φ evaluated at the final Ω (no transient from
  the early, poorly conditioned LSD estimates); O(d³ + e²d) per forward.

* ``"gradient"`` (inversion-free, NTD-style, Table 3.1). Per step t, after the critic's update
  with transition t (so L̂_t uses Ω_t):

      w := βw,
      c_t = r_{t+1} − R̂_t,            δ_t = c_t − wᵀφ_ι,t,
      w := w + α_w [δ_t φ_ι,t + (1 − √ι) L̂(s_t) c_t],
      R̂ := running mean of r (forgetting ρ = ``mean_forgetting``; R̂_t excludes r_{t+1}).

  ``normalize_step=True`` (normalized LMS) uses α_w = α̃_w / m_t, m_t the running mean of
  ‖φ_ι‖² over the steps so far including t (same forgetting ρ): the recursion is then invariant
  to the scale of the features and stable for α̃_w < 2 (the LMS condition α‖φ_ι‖² < 2 holds on
  average), where a fixed α_w must be chosen per task (three_state's φ(S3) = [1, 10] makes
  ‖ψ‖² ~ 25 and α_w = 0.1 diverge).

  The bracket is φ_t c_t − φ_ι,t φ_ι,tᵀ w, whose mean is ∇R − G_ι w: the mean ODE has the unique
  stable point G_ι⁻¹∇R (β = 1). At ι = 1 it is the LMS rule w := w + α_w δφ of Theorem 3's
  regression. **No trace λ_w:** the regression target is the immediate reward and the temporal
  credit is carried by L̂ (that is what Theorem 3 buys); a trace z = λz + φ would make the
  fixed point Σ_k λᵏ E[φ_{t−k} c_t] ≠ ∇R, so the option is not offered.

**Shapes and chains.** θ is ``[*pop, d]``; a slice is ``[*pop, *rest, T]`` in time order. Every
chain (``*rest``, set by ``chain_shape``) has its own LSD-critic learner (population
``(*pop, *rest)``) and its own statistics; a learner's estimate pools its chains (the increments
or the statistics averaged over them). Slices of any length T give the same state as T slices of
one step. ``train_critic=False`` freezes the critic (e.g. one carrying the exact LSD, to isolate
the regression from the LSD error).

**Streaming** (docs/design.md, *Streaming losses*): the recursion is written once, as the
private step body that :meth:`NSGLoss.step` (the per-step runner's
:class:`~torchrl_nsg.objectives.common.Transition`, whose observation is the critic's input,
mapped per step by the critic's ``featurize_pair``) and ``forward`` (the input read from the
``lsd_observation`` keys, the whole slice mapped in one call) both call: the critic's plain-tensor
:meth:`~torchrl_nsg.modules.lsd_critic.LSDCritic.step`, then the statistics. The least-squares
sums are kept as one moment matrix per chain, M = Σ β^{T−1−t} u_t u_tᵀ with
u = [ψ; x; 1; r] (``baseline="b"``: u = [ψ; x; p; r], p's last entry the 1), so a step is one
outer product; ``n``, ``s_r``, ``s_psi``, … and ``C_pp``, ``H_xp``, X, y are its blocks (X, y
averaged over a learner's chains). Ω is read only where needed: per step for the gradient
estimator, per slice (:meth:`NSGLoss.end_slice`, after every step on the runner) for the
least-squares solve.

**Any actor.** ψ comes from the policy's ``score``: the analytic score of a
:class:`~torchrl_nsg.modules.FinitePolicy`, or ``torch.func`` per-sample gradients of any TorchRL
``ProbabilisticActor`` (wrapped by :func:`~torchrl_nsg.modules.as_score_policy`), d its number of
learned parameters; the critic's basis is x(s) = ``lsd_feature_map(s)`` when the observation is
not the state's feature vector. ``"gradient"`` costs O(de) per step; ``"least_squares"`` keeps a
(d + e + 2)² moment matrix per chain and solves d×d per slice (small d). The exact reference is
for :class:`~torchrl_nsg.modules.FinitePolicy` only.

**Faults.** A transition with a non-finite observation, basis, score or reward marks its
learner ``faulted`` for good: the critic is fed zeros for that chain (its batched solves stay
finite for the others), and ŵ of that learner is NaN from then on (flagged ``diverged``: zero
actor step; the runner stops it). The other learners are unaffected.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey

from torchrl_nsg._lms import GainMonitor, check_max_gain
from torchrl_nsg._tracing import host_finite
from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.exact import analyze, differential_action_values, weighted_least_squares
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.modules.score_policy import ScorePolicy
from torchrl_nsg.modules.value_critic import mean_over_chains
from torchrl_nsg.objectives._exact_reference import ExactReference, angle_degrees
from torchrl_nsg.objectives.common import DEFAULT_FISHER_FORGETTING, Transition
from torchrl_nsg.objectives.lsd_loss import LSDStreamingLoss

__all__ = ["NSG_BASELINES", "NSG_ESTIMATORS", "NSGLoss", "exact_interpolated_npg"]

NSG_ESTIMATORS = ("least_squares", "gradient")
NSG_BASELINES = ("mean", "b")
NSG_BASELINE_FITS = ("least_squares", "td")


def exact_interpolated_npg(
    P: torch.Tensor, R: torch.Tensor, pi: torch.Tensor, score: torch.Tensor, iota: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact ``(G_ι⁺∇R [..., n], residual ‖G_ι w − ∇R‖/‖∇R‖ [...])`` with
    G_ι = F̄_a + ι F_s (ch. 4.5), ``P, R [..., S, A, S]``, ``pi [..., S, A]``,
    ``score [..., S, A, n]``.

    Solved as the weighted least-squares problem with the stacked rows ψ(s, a) (weight dπ, target
    the differential advantage A(s, a)) and ∇ln d(s) (weight ι d(s), target 0): its normal
    equations are (F̄_a + ιF_s) w = Σ dπ ψ A = ∇R. ι = 1 and ι = 0 agree with
    ``analyze(...)["nsg"]`` and ``["kakade_npg"]`` (same normal equations, other rows).
    """
    iota = check_in_range("iota", iota, 0.0, 1.0)
    an = analyze(P, R, pi, score, natural=())

    batch = an.batch_size
    S, A, n = score.shape[-3], score.shape[-2], score.shape[-1]
    d, L, grad = an["stationary"], an["lsd"], an["policy_gradient"]
    _, _, Q = differential_action_values(
        P.expand(*batch, S, A, S), R.expand(*batch, S, A, S), pi.expand(*batch, S, A), d
    )
    pi = pi.expand(*batch, S, A)
    adv = Q - (pi * Q).sum(-1, keepdim=True)
    weights = torch.cat([(d.unsqueeze(-1) * pi).reshape(*batch, S * A), iota * d], -1)
    basis = torch.cat([score.expand(*batch, S, A, n).reshape(*batch, S * A, n), L], -2)
    target = torch.cat([adv.reshape(*batch, S * A), torch.zeros_like(d)], -1)
    w, _ = weighted_least_squares(weights, basis, target)
    G = an["fisher_action"] + iota * an["fisher_state"]
    res = (G @ w.unsqueeze(-1)).squeeze(-1) - grad
    return w, res.norm(dim=-1) / grad.norm(dim=-1).clamp_min(torch.finfo(grad.dtype).tiny)


class _NSGReference(ExactReference):
    """An :class:`ExactReference` that also gives the exact G_ι⁺∇R at the current θ."""

    def natural_gradient(self, iota: float) -> torch.Tensor:
        with torch.no_grad():
            pi, score = self.policy.table(self.features)
            w, _ = exact_interpolated_npg(self.P, self.R, pi, score, iota)
        return w.expand(*self.policy.population_shape, w.shape[-1])


def _scaled_pinv_solve(A: torch.Tensor, b: torch.Tensor, rcond: float) -> torch.Tensor:
    """``A⁺b`` for symmetric PSD ``A [N, d, d]``, ``b [N, d]`` with Jacobi scaling and the relative
    eigenvalue cutoff ``rcond`` (see the module docstring); zero where A = 0."""
    diag = torch.diagonal(A, dim1=-2, dim2=-1)
    scale = torch.where(diag > 0, diag.clamp_min(torch.finfo(A.dtype).tiny).rsqrt(), 1.0)
    As = scale.unsqueeze(-1) * A * scale.unsqueeze(-2)
    As = 0.5 * (As + As.transpose(-1, -2))
    evals, evecs = torch.linalg.eigh(As)
    top = evals[..., -1:].clamp_min(torch.finfo(A.dtype).tiny)
    keep = evals > rcond * top
    inv = torch.where(keep, 1.0 / torch.where(keep, evals, torch.ones_like(evals)), 0.0)
    bs = scale * b
    y = torch.einsum("...ij,...j->...i", evecs, inv * torch.einsum("...ji,...j->...i", evecs, bs))
    return scale * y


class NSGLoss(LSDStreamingLoss):
    """Model-free NSG estimate ŵ ≈ G_ι⁻¹∇R (Theorem 3 with an LSLSD critic) as a TorchRL loss.

    ``forward(td)`` computes ψ_t (written into ``td`` under the critic's ``score_key``), updates
    the LSD critic (unless ``train_critic=False``) and the regression statistics with the slice
    (unless ``update=False``), and returns ``loss_actor = −Σ θ·ŵ`` (ŵ detached), so that
    ``torch.optim.SGD(policy.parameters(), lr=α)`` performs θ := θ + αŵ. The per-step runner
    :func:`~torchrl_nsg.training.run_online` calls :meth:`step` (the same recursion) with the
    observation as the critic's input (the default keys).

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.ScorePolicy` (e.g. a
            :class:`~torchrl_nsg.modules.FinitePolicy`, ``theta [*pop, d]``) or any TorchRL
            ``ProbabilisticActor`` (wrapped in an :class:`~torchrl_nsg.modules.ActorScorePolicy`:
            d = its number of learned parameters, ψ by ``torch.func``; the direction goes to
            its own parameters). ``"least_squares"`` keeps a (d + e + 2)² moment matrix per
            chain and solves a d×d system per slice: for small d; use ``"gradient"`` (O(d·e)
            per step) for a deep actor.
        lsd_critic: an :class:`~torchrl_nsg.modules.lsd_critic.LSDCritic` with ``n_params = d``
            and population ``(*pop, *chain_shape)``, reading its input from the
            ``lsd_observation`` keys; default one with ``lam``, ``sign``, β = ``lsd_beta``, the
            policy's dtype and the basis x(s) = ``lsd_feature_map(s)`` (or the 1-D observation).
        lsd_feature_map: the default critic's state features, a callable / ``nn.Module``
            ``observation [*, obs_dim] -> x(s) [*, e]`` (``None``: x(s) is the observation, as
            on the finite MDPs). Needed when the observation is not a feature vector, and
            wanted for a gymnasium observation (RBF or random features of CartPole's state).
            With a given ``lsd_critic``, give the map to the critic instead.
        estimator: ``"least_squares"`` or ``"gradient"`` (module docstring).
        iota: ι ∈ [0, 1] of the metric G_ι = F̄_a + ιF_s (1: NSG, 0: Kakade's F̄_a).
        beta: forgetting β ∈ [0, 1] (of the statistics for ``"least_squares"``, of w for
            ``"gradient"``).
        alpha_w: step size α_w > 0 of ``"gradient"`` (α̃_w when ``normalize_step``).
        normalize_step: divide α_w by the running mean of ‖φ_ι‖² (module docstring).
        mean_forgetting: ρ ∈ (0, 1] of the running mean R̂ of ``"gradient"`` (1: plain mean;
            ``"least_squares"`` centers with the β-forgotten mean of its own statistics).
        rcond: relative eigenvalue cutoff ∈ (0, 1) of the least-squares solve.
        baseline: ``"mean"`` (r − R̂) or ``"b"`` (r − υᵀp(s, s'), least squares only).
        ridge: ϱ ≥ 0 of the baseline fit υ = (X + ϱI)⁻¹y.
        lam, sign: of the default critic (λ ∈ [0, 1); ``"plus"`` or ``"printed"``).
        lsd_beta: forgetting of the default critic's statistics (``None``: ``beta``).
        chain_shape: the ``*rest`` dims of the slices for the default critic.
        train_critic: update the critic with the slices (``False``: keep its Ω).
        P, R, features: optional exact reference (see :meth:`set_exact_reference`;
            :class:`~torchrl_nsg.modules.FinitePolicy` only, refused naming ``P`` otherwise).
        max_fisher_norm, fisher_forgetting: the Fisher-length actor step (``None``: off;
            :meth:`~torchrl_nsg.objectives.common.StreamingLoss.configure_fisher_step`).
        max_gain: ``None`` (the recursion as written, bit for bit) or a bound on the per-step
            gain α_w·‖φ_ι‖² of the ``"gradient"`` estimator's w recursion (an LMS filter on the
            regressor φ_ι = ψ + √ι L̂(s); the step is cut to α_w·min(1, max_gain/gain) on that
            learner and step: a deviation from the thesis, docs/design.md, *Stability
            options*); one number or one per learner. Outputs ``gain``, ``gain_peak``,
            ``capped_share``.
        update: default of ``forward``'s ``update``.
        baseline_fit: ``"least_squares"`` (υ fitted to r) or ``"td"`` (υ the average-reward
            LSTD(0) value, so that r − υᵀp is the TD error; ``baseline="b"`` only).
        target_lsd: keep the LSD term L̂(s)(r − ρ) in the right side b (``False``: b = Σψ(r − ρ),
            the same limit with the exact value baseline; least squares only). See
            docs/design.md, *Model-free NSG centering*; :meth:`set_iota` sets ι per learner.

    Shapes: a slice ``[*pop, *rest, T]`` with ``observation [*pop, *rest, T, *obs_shape]``,
    ``action [*pop, *rest, T, *action_shape]``, ``("next", "reward") [*pop, *rest, T, 1]``; x
    ``[*pop, *rest, T, e]``, ψ ``[*pop, *rest, T, d]`` (written into the slice under the
    critic's ``score_key``), Ω ``[*pop, *rest, e, d]``, ŵ ``[*pop, d]``. ``in_keys``:
    ``observation``, ``reward``, ``action`` and the two ``lsd_observation`` keys (the
    ``next_observation`` key is the per-step face's); ``done`` is not read: the task is read as
    continuing; on an episodic env the step from the final observation to the reset one is not
    a transition of the slice (the critic sees the chain jump), unless it is fed as one through
    :meth:`step` (ψ = 0, as ``torchrl_nsg/gym_learners.py`` does).

    Output keys (``out_keys``): ``loss_actor`` (scalar); per learner ``nsg_estimate`` ŵ
    ``[*pop, d]``, ``nsg_norm`` ``[*pop]``, ``reward_estimate`` R̂ ``[*pop]``, ``baseline_param`` υ
    ``[*pop, e + 1]`` (``baseline="b"`` only), ``diverged`` ``[*pop]`` (ŵ not
    finite, e.g. after a non-finite observation of that learner: its actor step is zero, the
    others are unaffected); with an exact
    reference also ``exact_natural_gradient`` G_ι⁺∇R ``[*pop, d]``, ``angle_to_exact`` (degrees)
    and ``relative_error`` ‖ŵ − w*‖/‖w*‖ ``[*pop]``.

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import FiniteMDPEnv, torus
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import NSGLoss
        >>> mdp = torus(3, generator=torch.Generator().manual_seed(0))
        >>> env = FiniteMDPEnv.from_mdp(mdp, batch_size=(4,), seed=0)
        >>> policy = SigmoidPolicy(3, population_shape=(4,), theta0=mdp.theta0)
        >>> loss = NSGLoss(policy, iota=1.0, beta=0.999)
        >>> from torchrl_nsg.training import run_online  # the per-step face
        >>> out = run_online(env, loss, steps=100, lr=0.1)
        >>> loss.direction().shape, bool(out["diverged"].any())
        (torch.Size([4, 3]), False)

        A TorchRL actor with a hidden layer (the inversion-free estimator, as a deep actor
        wants), the LSD basis a fixed random-feature map of the observation, on a slice:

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
        >>> loss = NSGLoss(actor, estimator="gradient", normalize_step=True, alpha_w=0.1,
        ...                lsd_feature_map=lambda s: torch.cos(s @ W + c))
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     td = FiniteMDPEnv.from_mdp(mdp, seed=0).rollout(50, actor)  # [T = 50]
        >>> out = loss(td)
        >>> out["nsg_estimate"].shape, bool(out["nsg_estimate"].isfinite().all())
        (torch.Size([50]), True)
        >>> sorted(out.keys()) == sorted(loss.out_keys)
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by ``forward``.

        Attributes:
            observation: φ(s_t) of the policy, ``[*pop, *rest, T, n]``.
            action: a_t, ``[*pop, *rest, T]``.
            reward: r_{t+1}, ``[*pop, *rest, T, 1]`` or ``[*pop, *rest, T]``.
            next_observation: φ(s_{t+1}).
            lsd_observation: the LSD critic's input at s_t (default: the policy's
                observation): x(s_t) ``[*pop, *rest, T, e]`` itself, or the observation that
                the critic's ``feature_map`` maps to it.
            next_lsd_observation: the same at s_{t+1}.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        next_observation: NestedKey = ("next", "observation")
        lsd_observation: NestedKey = "observation"
        next_lsd_observation: NestedKey = ("next", "observation")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    _in_key_fields = ("observation", "reward", "action", "lsd_observation", "next_lsd_observation")
    _slice_fields = _in_key_fields
    _critic_input_fields = ("lsd_observation", "next_lsd_observation")
    _stat_buffer = "w"
    _reference_class = _NSGReference

    def __init__(
        self,
        actor_network: ScorePolicy | ProbabilisticTensorDictSequential,
        lsd_critic: LSDCritic | None = None,
        *,
        estimator: str = "least_squares",
        iota: float = 1.0,
        beta: float = 1.0,
        alpha_w: float = 0.05,
        mean_forgetting: float = 1.0,
        normalize_step: bool = False,
        rcond: float = 1e-12,
        baseline: str = "mean",
        ridge: float = 1e-8,
        lam: float = 0.0,
        sign: str = "plus",
        lsd_beta: float | None = None,
        chain_shape: Sequence[int] = (),
        train_critic: bool = True,
        P: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        max_fisher_norm: float | torch.Tensor | None = None,
        fisher_forgetting: float = DEFAULT_FISHER_FORGETTING,
        max_gain: float | torch.Tensor | None = None,
        update: bool = True,
        lsd_feature_map: Callable[[torch.Tensor], torch.Tensor] | None = None,
        baseline_fit: str = "least_squares",
        target_lsd: bool = True,
    ) -> None:
        super().__init__()
        has_reference = P is not None or R is not None or features is not None
        actor_network = self._score_policy(actor_network, has_reference)
        if estimator not in NSG_ESTIMATORS:
            raise ValueError(f"estimator: must be one of {list(NSG_ESTIMATORS)}, got {estimator!r}")
        self.estimator = estimator
        self.iota = check_in_range("iota", iota, 0.0, 1.0)
        self.beta = check_in_range("beta", beta, 0.0, 1.0)
        self.alpha_w = check_positive("alpha_w", alpha_w)
        self.mean_forgetting = check_in_range(
            "mean_forgetting", mean_forgetting, 0.0, 1.0, low_inclusive=False
        )
        self.rcond = check_in_range(
            "rcond", rcond, 0.0, 1.0, low_inclusive=False, high_inclusive=False
        )
        if baseline not in NSG_BASELINES:
            raise ValueError(f"baseline: must be one of {list(NSG_BASELINES)}, got {baseline!r}")
        if baseline == "b" and estimator != "least_squares":
            raise ValueError("baseline: 'b' is available with estimator='least_squares' only")
        self.baseline = baseline
        self.ridge = check_positive("ridge", ridge, allow_zero=True)
        if not isinstance(normalize_step, bool):
            raise ValueError(f"normalize_step: expected a bool, got {normalize_step!r}")
        self.normalize_step = normalize_step
        if not isinstance(train_critic, bool):
            raise ValueError(f"train_critic: expected a bool, got {train_critic!r}")
        self.train_critic = train_critic
        if baseline_fit not in NSG_BASELINE_FITS:
            raise ValueError(
                f"baseline_fit: must be one of {list(NSG_BASELINE_FITS)}, got {baseline_fit!r}"
            )
        if baseline_fit == "td" and baseline != "b":
            raise ValueError("baseline_fit: 'td' fits the pair-feature baseline (baseline='b')")
        self.baseline_fit = baseline_fit
        if not isinstance(target_lsd, bool):
            raise ValueError(f"target_lsd: expected a bool, got {target_lsd!r}")
        if not target_lsd and estimator != "least_squares":
            raise ValueError("target_lsd: False is available with estimator='least_squares' only")
        self.target_lsd = target_lsd
        pop = actor_network.population_shape
        d = actor_network.n_params
        kw = self._build_lsd(
            actor_network,
            lsd_critic,
            chain_shape,
            update,
            lam=lam,
            beta=self.beta if lsd_beta is None else lsd_beta,
            sign=sign,
            feature_map=lsd_feature_map,
        )
        cpop = self.lsd_critic.population_shape
        e = self.lsd_critic.n_features
        self.register_buffer("w", torch.zeros((*pop, d), **kw))
        if estimator == "least_squares":
            # u = [ψ; x; 1; r] or [ψ; x; p; r] (p = [x − x'; 1]): index of the 1 and of r
            self._one = d + e if baseline == "mean" else d + 2 * e
            self._r = self._one + 1
            D = self._r + 1
            #: moment matrix Σ u uᵀ per chain (module docstring, *Streaming*)
            self.register_buffer("M", torch.zeros((*cpop, D, D), **kw))
            if baseline == "b":
                self.register_buffer("upsilon", torch.zeros((*pop, e + 1), **kw))
        else:
            self.register_buffer("r_sum", torch.zeros(pop, **kw))
            self.register_buffer("r_count", torch.zeros(pop, **kw))
            self.register_buffer("phi_sq_sum", torch.zeros(pop, **kw))
            self.register_buffer("step_size", torch.full(pop, self.alpha_w, **kw))
        self.max_gain = check_max_gain(max_gain, pop)
        if self.max_gain is not None:
            if estimator != "gradient":
                raise ValueError(
                    "max_gain: bounds the gain of the 'gradient' estimator's w recursion; "
                    f"estimator={estimator!r} solves its statistics"
                )
            #: the bounded gain of the w recursion (torchrl_nsg._lms), only when asked for
            self.gain_monitor = GainMonitor(self.max_gain, pop, kw["dtype"])
        self._finish_lsd(P, R, features, max_fisher_norm, fisher_forgetting)

    # ------------------------------------------------------------------------------------------
    def exact_natural_gradient(self) -> torch.Tensor | None:
        """G_ι⁺∇R ``[*pop, d]`` of the attached reference at the current θ (``None`` if none)."""
        return None if self._reference is None else self._reference.natural_gradient(self.iota)

    # ----- blocks of the moment matrix (least squares) -------------------------------------------
    def _block(self, rows: slice | int, cols: slice | int) -> torch.Tensor:
        if self.estimator != "least_squares":
            raise AttributeError("the least-squares statistics exist for estimator='least_squares'")
        return self.M[..., rows, cols]

    @property
    def _sl(self) -> tuple[slice, slice, slice]:
        d, e = self.actor_network.n_params, self.lsd_critic.n_features
        return slice(0, d), slice(d, d + e), slice(d + e, d + 2 * e + 1)

    @property
    def n(self) -> torch.Tensor:
        """Σ 1 ``[*pop, *rest]``."""
        return self._block(self._one, self._one)

    @property
    def s_r(self) -> torch.Tensor:
        """Σ r ``[*pop, *rest]``."""
        return self._block(self._one, self._r)

    @property
    def s_psi(self) -> torch.Tensor:
        """Σ ψ ``[*pop, *rest, d]``."""
        return self._block(self._sl[0], self._one)

    @property
    def s_x(self) -> torch.Tensor:
        """Σ x ``[*pop, *rest, e]``."""
        return self._block(self._sl[1], self._one)

    @property
    def s_psir(self) -> torch.Tensor:
        """Σ ψ r ``[*pop, *rest, d]``."""
        return self._block(self._sl[0], self._r)

    @property
    def s_xr(self) -> torch.Tensor:
        """Σ x r ``[*pop, *rest, e]``."""
        return self._block(self._sl[1], self._r)

    @property
    def S_pp(self) -> torch.Tensor:
        """Σ ψψᵀ ``[*pop, *rest, d, d]``."""
        return self._block(self._sl[0], self._sl[0])

    @property
    def S_xp(self) -> torch.Tensor:
        """Σ xψᵀ ``[*pop, *rest, e, d]``."""
        return self._block(self._sl[1], self._sl[0])

    @property
    def S_xx(self) -> torch.Tensor:
        """Σ xxᵀ ``[*pop, *rest, e, e]``."""
        return self._block(self._sl[1], self._sl[1])

    @property
    def C_pp(self) -> torch.Tensor:
        """Σ ψpᵀ ``[*pop, *rest, d, e + 1]`` (``baseline="b"``)."""
        return self._block(self._sl[0], self._sl[2])

    @property
    def H_xp(self) -> torch.Tensor:
        """Σ xpᵀ ``[*pop, *rest, e, e + 1]`` (``baseline="b"``)."""
        return self._block(self._sl[1], self._sl[2])

    @property
    def X(self) -> torch.Tensor:
        """Σ ppᵀ averaged over a learner's chains ``[*pop, e + 1, e + 1]`` (``baseline="b"``)."""
        return self._mean(self._block(self._sl[2], self._sl[2]), 2)

    @property
    def y(self) -> torch.Tensor:
        """Σ p r averaged over a learner's chains ``[*pop, e + 1]`` (``baseline="b"``)."""
        return self._mean(self._block(self._sl[2], self._r), 1)

    # ------------------------------------------------------------------------------------------
    def _pop_dims(self) -> int:
        npop = self.__dict__.get("_npop")
        return len(self.actor_network.population_shape) if npop is None else npop

    def _mean(self, x: torch.Tensor, ntrail: int) -> torch.Tensor:
        return mean_over_chains(x, self._pop_dims(), ntrail)

    def _per_chain(self, x: torch.Tensor, ntrail: int) -> torch.Tensor:
        """Reshape a per-learner ``x [*pop, *trail]`` to broadcast against ``[*pop, *rest, …]``."""
        npop = self._pop_dims()
        return x.reshape((*x.shape[:npop], *([1] * len(self.chain_shape)), *x.shape[npop:]))

    # ----- the recursion (one transition; both faces call it) ---------------------------------
    def prepare(self, chains: torch.Size) -> None:
        """The shared checks and caches (:meth:`LSDStreamingLoss.prepare`) and whether the
        critic's input keys are the observation's (what the per-step face needs)."""
        super().prepare(chains)
        keys = self.tensor_keys
        self.__dict__["_lsd_is_obs"] = (keys.lsd_observation, keys.next_lsd_observation) == (
            keys.observation,
            keys.next_observation,
        )

    def step(self, transition: Transition) -> None:
        """One transition of every chain (the per-step face): the observation is the critic's
        basis x (the default ``lsd_observation`` keys; other keys are refused here). Call
        :meth:`prepare` first (``forward`` and the runner do)."""
        if not self._lsd_is_obs:
            raise ValueError(
                "lsd_observation: the per-step face feeds the observation as the critic's basis; "
                "keys set apart from the observation need forward() on a slice"
            )
        super().step(transition)

    def _advance(
        self, x: torch.Tensor, xn: torch.Tensor, psi: torch.Tensor, r: torch.Tensor
    ) -> None:
        """The step body of both faces (module docstring, *Estimators*): the critic's step,
        then the moment matrix M (least squares) or the inversion-free step (gradient).
        ``x``, ``xn [*cpop, e]``, ``psi [*cpop, d]``, ``r [*cpop]``."""
        dt = self._dt
        psi, x, xn, r = psi.to(dt), x.to(dt), xn.to(dt), r.to(dt)
        b = self._buffers
        r1 = r.unsqueeze(-1)
        if self.estimator == "least_squares":
            if self.baseline == "b":
                u = torch.cat([psi, x, x - xn, self._ones, r1], -1)
            else:
                u = torch.cat([psi, x, self._ones, r1], -1)
            chk = u if self.baseline == "b" else torch.cat([u, xn], -1)
        else:
            chk = torch.cat([psi, x, xn, r1], -1)
        # a sum is finite only if every term is (an overflowing sum only takes the slow path;
        # traced: always the masked containment, the same numbers when every entry is finite)
        cx, cxn, cpsi = x, xn, psi
        if not host_finite(chk.sum()):
            cx, cxn, cpsi = self._contain(x, xn, psi, r)
        critic = self._critic
        if self.train_critic:
            critic.step(cx, cxn, cpsi)
        if self.estimator == "least_squares":
            M = b["M"]
            if self._beta_mul is not None:
                M.mul_(self._beta_mul)
            M.add_(u.unsqueeze(-1) * u.unsqueeze(-2))
        else:
            om = critic.estimate() if self.train_critic else critic.omega  # Ω_t
            self._gradient_step(psi, x, r, om)
        b["steps"].add_(1)

    def _gradient_step(
        self, psi: torch.Tensor, x: torch.Tensor, rew: torch.Tensor, omega: torch.Tensor
    ) -> None:
        """One step of the inversion-free recursion (module docstring); ``psi [*cpop, d]``,
        ``x [*cpop, e]``, ``rew [*cpop]``, ``omega [*cpop, e, d]``."""
        b = self._buffers
        w, r_sum, r_count = b["w"], b["r_sum"], b["r_count"]
        k = math.sqrt(self.iota)
        nrest = self._nrest
        lsd = (x.unsqueeze(-2) @ omega).squeeze(-2)  # L̂(s_t) [*cpop, d]
        phi_i = psi + k * lsd
        r_hat = torch.where(r_count > 0, r_sum / r_count.clamp_min(1e-300), 0.0)
        c = rew - (self._per_chain(r_hat, 0) if nrest else r_hat)  # [*cpop]
        if self._beta_mul is not None:
            w.mul_(self._beta_mul)
        delta = c - (phi_i * (self._per_chain(w, 1) if nrest else w)).sum(-1)
        inc = delta.unsqueeze(-1) * phi_i + (1.0 - k) * lsd * c.unsqueeze(-1)
        rho = self.mean_forgetting
        r_count.mul_(rho).add_(1.0)
        step_size = b["step_size"]
        if self.normalize_step:
            phi_sq = b["phi_sq_sum"]
            phi_sq.mul_(rho).add_(self._mean(phi_i.pow(2).sum(-1), 0))
            m = phi_sq / r_count
            tiny = torch.finfo(m.dtype).tiny
            step_size.copy_(torch.where(m > 0, self.alpha_w / m.clamp_min(tiny), 0.0))
        mon = self._modules.get("gain_monitor")
        if mon is not None:  # max_gain: α_w·|φ_ιᵀφ_ι| ≤ max_gain (torchrl_nsg._lms)
            step_size = mon.rate(step_size, phi_i, phi_i, self._npop)
        w.add_(step_size.unsqueeze(-1) * (self._mean(inc, 1) if nrest else inc))
        r_sum.mul_(rho).add_(self._mean(rew, 0) if nrest else rew)

    def end_slice(self) -> None:
        """``"least_squares"``: the baseline fit υ (``baseline="b"``) and the solve ŵ with the
        critic's current Ω (read here, once per slice). Faulted learners get ŵ = NaN."""
        b = self._buffers
        if self.estimator == "least_squares":
            if self.baseline == "b" and self.baseline_fit == "td":
                b["upsilon"].copy_(self._td_baseline())
            elif self.baseline == "b":
                M, spp = b["M"], slice(self._one - self.lsd_critic.n_features, self._one + 1)
                X, y = self._mean(M[..., spp, spp], 2), self._mean(M[..., spp, self._r], 1)
                k = X.shape[-1]
                eye = torch.eye(k, dtype=X.dtype, device=X.device)
                u, _ = torch.linalg.solve_ex(X + self.ridge * eye, y.unsqueeze(-1))
                b["upsilon"].copy_(u.squeeze(-1))
            b["w"].copy_(self._solve())
        if self._any_faulted():
            b["w"].masked_fill_(b["faulted"].unsqueeze(-1), math.nan)

    def direction(self) -> torch.Tensor:
        """ŵ ``[*pop, d]`` (as of the last :meth:`end_slice`)."""
        return self._buffers["w"]

    def reward_estimate(self) -> torch.Tensor:
        """R̂ ``[*pop]`` (zero before any data)."""
        if self.estimator == "least_squares":
            return self._reward_estimate(self._buffers["M"])
        num, den = self.r_sum, self.r_count
        return torch.where(den > 0, num / den.clamp_min(1e-300), torch.zeros_like(num))

    def _reward_estimate(self, M: torch.Tensor) -> torch.Tensor:
        num, den = (
            self._mean(M[..., self._one, self._r], 0),
            self._mean(M[..., self._one, self._one], 0),
        )
        return torch.where(den > 0, num / den.clamp_min(1e-300), torch.zeros_like(num))

    def _omega(self) -> torch.Tensor:
        critic = self.lsd_critic
        return critic.estimate() if self.train_critic else critic.omega

    def _solve(self) -> torch.Tensor:
        """ŵ ``[*pop, d]`` of the least-squares estimator from the statistics and current Ω."""
        M = self._buffers["M"]
        d, e = self.w.shape[-1], self.lsd_critic.n_features
        one, ir = self._one, self._r
        sp, sx = slice(0, d), slice(d, d + e)
        nrest = len(self.chain_shape)
        om = self._omega()  # [*cpop, e, d]
        omt = om.transpose(-1, -2)
        k = math.sqrt(self.iota)
        s_psir, s_xr = M[..., sp, ir], M[..., sx, ir]
        if self.baseline == "b":
            spp = slice(d + e, d + 2 * e + 1)
            ups = self._buffers["upsilon"]
            u = (self._per_chain(ups, 1) if nrest else ups).unsqueeze(-1)  # [*pop, *1, e+1, 1]
            b_psi = s_psir - (M[..., sp, spp] @ u).squeeze(-1)
            b_x = s_xr - (M[..., sx, spp] @ u).squeeze(-1)
        else:
            rh = self._reward_estimate(M)
            rh = (self._per_chain(rh, 0) if nrest else rh).unsqueeze(-1)  # [*pop, *1, 1]
            b_psi = s_psir - rh * M[..., sp, one]
            b_x = s_xr - rh * M[..., sx, one]
        b = b_psi + (omt @ b_x.unsqueeze(-1)).squeeze(-1) if self.target_lsd else b_psi
        C = omt @ M[..., sx, sp]  # [*cpop, d, d]
        it = self.__dict__.get("_iota_now")
        if it is None:
            ck, ci = k, self.iota
        else:  # a per-learner ι [*pop] (set_iota)
            ci = (self._per_chain(it, 0) if nrest else it)[..., None, None]
            ck = ci.sqrt()
        A = M[..., sp, sp] + ck * (C + C.transpose(-1, -2)) + ci * (omt @ M[..., sx, sx] @ om)
        n = self._mean(M[..., one, one], 0)
        A, b = self._mean(A, 2), self._mean(b, 1)
        nn = n.clamp_min(1e-300)
        A, b = A / nn[..., None, None], b / nn[..., None]
        self.__dict__["_metric"] = A  # Ā = Σφ_ιφ_ιᵀ/n of this solve (metric())
        pop = self.actor_network.population_shape
        Af, bf = A.reshape(-1, d, d), b.reshape(-1, d)
        ok = torch.isfinite(Af).all(-1).all(-1) & torch.isfinite(bf).all(-1)
        eye = torch.eye(d, dtype=Af.dtype, device=Af.device)
        Af = torch.where(ok[:, None, None], Af, eye)
        bf = torch.where(ok[:, None], bf, torch.zeros_like(bf))
        w = _scaled_pinv_solve(Af, bf, self.rcond)
        w = torch.where(ok[:, None], w, torch.full_like(w, math.nan))
        return w.reshape(*pop, d)

    def metric(self) -> torch.Tensor | None:
        """The metric estimate Ā = Σ φ_ι φ_ιᵀ / n ``[*pop, d, d]`` of the last least-squares
        solve (ŵ = Ā⁺b̄; ``None`` before one), e.g. for a step restricted to the free logits
        of a box (``experiments/model_free_nsg.py``)."""
        return self.__dict__.get("_metric")

    def set_iota(self, iota: torch.Tensor | None) -> None:
        """Per-learner ι ``[*pop]`` in [0, 1] for the next least-squares solves (e.g. from a
        reliability criterion of the LSD estimate, updated while learning); ``None`` returns to
        the constructor's ``iota``. Only the metric G_ι changes: b = Σφ(r − ρ) does not depend
        on ι (module docstring)."""
        if iota is None:
            self.__dict__["_iota_now"] = None
            return
        if self.estimator != "least_squares":
            raise ValueError("iota: a per-learner ι is available with estimator='least_squares'")
        pop = self.actor_network.population_shape
        if not torch.is_tensor(iota) or tuple(iota.shape) != tuple(pop):
            raise ValueError(f"iota: expected a tensor of shape {tuple(pop)}")
        if not bool(((iota >= 0) & (iota <= 1)).all()):
            raise ValueError("iota: every entry must lie in [0, 1]")
        self.__dict__["_iota_now"] = iota.to(self.w.dtype).clone()

    def _td_baseline(self) -> torch.Tensor:
        """υ = [v; R̂] ``[*pop, e + 1]`` of ``baseline_fit="td"``: the average-reward LSTD(0)
        fixed point Σ x(x − x')ᵀ v = Σ x (r − R̂) (minimum-norm solution: v is defined up to
        the constants in span x, which leave v·(x − x') unchanged), so that
        υᵀp = R̂ + ĥ(s) − ĥ(s') with ĥ = vᵀx and r − υᵀp is the TD error (docs/design.md,
        *Model-free NSG centering*)."""
        M = self._buffers["M"]
        d, e = self.w.shape[-1], self.lsd_critic.n_features
        sx, spp = slice(d, d + e), slice(d + e, d + 2 * e + 1)
        H = self._mean(M[..., sx, spp], 2)  # Σ x pᵀ [*pop, e, e + 1]
        sxr = self._mean(M[..., sx, self._r], 1)  # Σ x r [*pop, e]
        r_hat = self._reward_estimate(M)  # [*pop]
        rhs = sxr - r_hat.unsqueeze(-1) * H[..., e]
        v = (torch.linalg.pinv(H[..., :e], rtol=1e-10) @ rhs.unsqueeze(-1)).squeeze(-1)
        return torch.cat([v, r_hat.unsqueeze(-1)], -1)

    def estimate(self) -> torch.Tensor:
        """ŵ ``[*pop, d]`` (least squares: solved from the statistics now; gradient: w), NaN for
        a faulted learner."""
        w = self._solve() if self.estimator == "least_squares" else self.w.detach().clone()
        if bool(self.faulted.any()):
            w = torch.where(self.faulted.unsqueeze(-1), math.nan, w)
        return w

    # ----- the TorchRL face ----------------------------------------------------------------------
    def _outputs(self, step_outputs: list, updated: bool) -> dict:
        w = self.direction().detach().clone()
        out = {
            "nsg_estimate": w,
            "nsg_norm": w.norm(dim=-1),
            "reward_estimate": self.reward_estimate(),
        }
        if self.baseline == "b":
            out["baseline_param"] = self.upsilon.clone()
        if self._reference is not None:
            ref = self._reference.natural_gradient(self.iota).to(w.dtype)
            out["exact_natural_gradient"] = ref
            out["angle_to_exact"] = angle_degrees(w, ref)
            out["relative_error"] = (w - ref).norm(dim=-1) / ref.norm(dim=-1)
        return out

    def extra_repr(self) -> str:
        return (
            f"estimator={self.estimator!r}, iota={self.iota}, beta={self.beta}, "
            f"alpha_w={self.alpha_w}, rcond={self.rcond}"
        )
