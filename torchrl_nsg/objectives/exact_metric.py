"""Exact-metric policy gradient learners (thesis ch. 5.5): θ := θ + α G(θ)⁺ ∇R(θ).

The direction is computed exactly by :func:`torchrl_nsg.exact.analyze` on a finite MDP for
G ∈ {I (ordinary PG), F̄_a (Kakade's NPG, eq 5.7), F_sa (the natural stationary policy gradient,
eq 5.4), -H̃ (the pseudo-Newton method of ch. 5.5.1 (iv))}. This is the chapter-5 comparison;
it needs no samples, so ``forward`` ignores its input tensordict (it may be empty).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from torchrl_nsg._validation import (
    UNSET,
    check_batch_broadcast,
    check_features,
    check_finite_tensor,
    check_int,
    check_positive,
    check_transition_tensor,
    renamed,
)
from torchrl_nsg.exact import (
    DEFAULT_RCOND,
    analyze,
    expected_reward,
    has_unique_recurrent_class,
    hessian,
    policy_chain,
    stationary_distribution,
)
from torchrl_nsg.exact.analysis import (
    pseudo_newton_solve,
    sigmoid_logit_hessian,
    sigmoid_logit_terms,
)
from torchrl_nsg.exact.markov import reachability
from torchrl_nsg.modules.finite_policies import FinitePolicy, SigmoidPolicy
from torchrl_nsg.objectives.common import LossConventions

__all__ = ["METRICS", "SATURATIONS", "STEP_RULES", "ExactMetricLoss"]

#: metric name -> key of :func:`analyze`'s output holding G⁺∇R.
METRICS = {
    "identity": "policy_gradient",
    "kakade": "kakade_npg",
    "nsg": "nsg",
    "newton": "pseudo_newton",
}
#: metrics solved by :func:`analyze`'s weighted least squares.
_NATURAL = ("kakade", "nsg")
STEP_RULES = ("fixed", "metric_length")
#: how a logit that reaches ``logit_bound`` is handled (see :class:`ExactMetricLoss`).
SATURATIONS = ("project", "clip")


def _check_args(
    policy, P, R, features, metric, step_rule, logit_bound, saturation, rcond, newton_floor,
    max_backtracks, coordinates,
) -> tuple[float | None, float, int]:  # fmt: skip
    """:class:`ExactMetricLoss`'s checks of its arguments, in the order a bad call meets them;
    returns ``logit_bound``, ``newton_floor`` and ``max_backtracks`` as checked."""
    for name, value in (("actor_network", policy), ("P", P), ("R", R), ("features", features)):
        if value is None:
            raise ValueError(f"{name}: required")
    if not isinstance(policy, FinitePolicy):
        raise ValueError(
            f"actor_network: expected a FinitePolicy (its π and ψ tables give the exact "
            f"direction), got {type(policy).__name__}"
        )
    if metric not in METRICS:
        raise ValueError(f"metric: must be one of {sorted(METRICS)}, got {metric!r}")
    if step_rule not in STEP_RULES:
        raise ValueError(f"step_rule: must be one of {list(STEP_RULES)}, got {step_rule!r}")
    if logit_bound is not None:
        logit_bound = check_positive("logit_bound", logit_bound)
    if saturation not in SATURATIONS:
        raise ValueError(f"saturation: must be one of {list(SATURATIONS)}, got {saturation!r}")
    if saturation == "clip" and (logit_bound is None or not isinstance(policy, SigmoidPolicy)):
        raise ValueError(
            "saturation: 'clip' needs a SigmoidPolicy and a logit_bound, got "
            f"{type(policy).__name__} with logit_bound={logit_bound!r}"
        )
    check_positive("rcond", rcond)
    check_transition_tensor("P", P)
    if R.shape != P.shape or not torch.isfinite(R).all():
        raise ValueError(
            f"R: expected finite tensor of shape {tuple(P.shape)}, got {tuple(R.shape)}"
        )
    S, fs = P.shape[-1], tuple(policy.feature_shape)
    if len(fs) == 1:
        check_features("features", features, S, fs[0])
    else:
        check_finite_tensor(
            "features", features, (S, *fs), what=f"[*M, S={S}, *feature_shape={fs}]"
        )
    try:
        torch.broadcast_shapes(P.shape[:-3], policy.population_shape)
    except RuntimeError:
        raise ValueError(
            f"P: batch shape {tuple(P.shape[:-3])} does not broadcast with the policy "
            f"population {tuple(policy.population_shape)}"
        ) from None
    check_batch_broadcast(
        actor_network=policy.population_shape,
        P=P.shape[:-3],
        features=features.shape[: features.ndim - 1 - len(fs)],
    )
    newton_floor = check_positive("newton_floor", newton_floor)
    max_backtracks = check_int("max_backtracks", max_backtracks, 0, strict=False)
    if coordinates not in ("auto", "theta", "logit"):
        raise ValueError(f"coordinates: must be 'auto', 'theta' or 'logit', got {coordinates!r}")
    return logit_bound, newton_floor, max_backtracks


class ExactMetricLoss(LossConventions, LossModule):
    """Loss whose gradient w.r.t. the policy parameters is minus the exact direction G⁺∇R.

    With ``torch.optim.SGD(policy.parameters(), lr=α)`` one optimizer step is exactly
    θ := θ + α·Δ, where Δ is

    * ``step_rule="fixed"``: Δ = G⁺∇R,
    * ``step_rule="metric_length"``: Δ = G⁺∇R / ‖G⁺∇R‖_G, so that ‖αΔ‖_G = α
      (‖w‖_G² = wᵀGw = ∇Rᵀw for w = G⁺∇R).

    Args:
        actor_network: a :class:`~torchrl_nsg.modules.FinitePolicy` whose ``theta`` is
            ``[*pop, n]`` (``policy``: its deprecated alias, removed in the next release).
        P, R: ``[*M, S, A, S]`` with ``*M`` broadcastable to the population shape (one MDP per
            learner, or one shared MDP).
        features: ``[*M, S, *feature_shape]`` feature table of the policy (its
            ``feature_shape``, e.g. ``(n_features,)``: a table of another size is refused, naming
            ``features``).
        metric: ``"identity"``, ``"kakade"``, ``"nsg"`` or ``"newton"`` (the pseudo-Newton metric
            -H̃ of ch. 5.5.1 (iv), see :func:`torchrl_nsg.exact.pseudo_newton_direction`; the
            Hessian is analytic for a :class:`SigmoidPolicy`, else n backward passes per step).
        step_rule: ``"fixed"`` or ``"metric_length"``.
        logit_bound: bound on the logits |θᵀφ(s)| of a :class:`SigmoidPolicy` (keeps every
            chain numerically ergodic and the metrics solvable; docs/design.md). ``None``
            disables it.
        saturation: how the bound acts (:class:`SigmoidPolicy` only). ``"project"``: after each
            optimizer step :meth:`after_step` projects θ so that every |θᵀφ(s)| ≤ ``logit_bound``
            (a state at the bound keeps its gradient and can come back). ``"clip"``: θ moves
            freely and the policy is π(a₀|s) = σ(clip(θᵀφ(s))) with the derivative of the clip,
            1 on ``[-logit_bound, logit_bound]`` (as ``torch.clamp``'s) and 0 beyond: a logit
            that steps past the bound has no gradient and no metric row or column from then on
            (for the natural metrics, solved in logit coordinates, its entry of the minimum-norm
            direction is 0, so it stays where it is; PG's θ-space step Φᵀ∇_uR still moves it).
            The thesis states neither; under a fixed α the two differ near saturation.
        newton_floor: relative eigenvalue floor of the pseudo-Newton metric.
        rcond: least-squares cutoff of the natural-gradient solves (see
            :data:`torchrl_nsg.exact.DEFAULT_RCOND`).
        coordinates: where the natural-gradient equation is solved. ``"logit"``: in the logit
            coordinates u = Φθ of a :class:`SigmoidPolicy` with square invertible features Φ (the
            thesis's random MDPs), then mapped back, w_θ = Φ⁻¹w_u — exact by the invariance of
            the natural gradient, and F·w = ∇R then holds to ~1e-10 relative even with condition
            numbers of 1e10 and beyond near saturated policies; ``"theta"``: directly on ψ_θ;
            ``"auto"``: logit when possible.
        monotone: safeguard every step by backtracking on the exact R: a learner's step is halved
            until R(θ_new) ≥ R(θ_old) − 1e-12(|R|+1), at most ``max_backtracks`` times, else
            rejected (counted in ``rejected_steps``). Near saturated policies the exact LSD loses
            accuracy (the chain mixes in ~e^|logit| steps) and a natural-gradient direction can be
            noise along nearly null metric directions; a clipped logit can also turn the rest of
            the step into a descent. The safeguard keeps the learners monotone without changing
            steps that ascend (all of them away from saturation). ``False``: plain updates.

    Output keys of ``forward``: ``loss_actor`` (scalar), and per learner ``average_reward``,
    ``grad_norm`` (‖∇R‖), ``direction_norm`` (‖Δ‖), ``diverged`` (bool: a non-finite direction was
    met; that learner's step is zero from then on and the others are unaffected).

    Example (20 exact NSG steps on two random MDPs raise both learners' average reward):
        >>> import torch
        >>> from torchrl_nsg.envs import random_mdp
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> from torchrl_nsg.objectives import ExactMetricLoss
        >>> mdp = random_mdp(5, batch_shape=(2,), generator=torch.Generator().manual_seed(0))
        >>> policy = SigmoidPolicy(5, population_shape=(2,), theta0=mdp.theta0)
        >>> loss = ExactMetricLoss(policy, mdp.P, mdp.R, mdp.features, metric="nsg")
        >>> opt = torch.optim.SGD(policy.parameters(), lr=0.5)
        >>> before = loss(None)["average_reward"]
        >>> for _ in range(20):
        ...     opt.zero_grad()
        ...     loss(None)["loss_actor"].backward()
        ...     opt.step()
        ...     loss.after_step()
        >>> bool((loss(None)["average_reward"] > before).all()), tuple(before.shape)
        (True, (2,))
    """

    @dataclass
    class _AcceptedKeys:
        """No tensordict input is read: the exact direction comes from the MDP tensors."""

    _no_critic_reason = "the direction is computed exactly from the MDP (P, R, features)"

    def _output_keys(self) -> list[str]:
        keys = ("loss_actor", "average_reward", "grad_norm", "direction_norm", "diverged")
        return [*keys, "rejected_steps"]

    def __init__(
        self,
        actor_network: FinitePolicy | None = None,
        P: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        *,
        metric: str = "nsg",
        step_rule: str = "fixed",
        logit_bound: float | None = 50.0,
        saturation: str = "project",
        rcond: float = DEFAULT_RCOND,
        coordinates: str = "auto",
        monotone: bool = True,
        max_backtracks: int = 10,
        newton_floor: float = 1e-8,
        policy: FinitePolicy | object = UNSET,
    ) -> None:
        super().__init__()
        policy = renamed(
            type(self).__name__, "policy", "actor_network", policy, actor_network, None
        )
        logit_bound, newton_floor, max_backtracks = _check_args(
            policy, P, R, features, metric, step_rule, logit_bound, saturation, rcond,
            newton_floor, max_backtracks, coordinates,
        )  # fmt: skip
        self.actor_network = policy
        self.metric = metric
        self.step_rule = step_rule
        self.logit_bound = logit_bound
        self.saturation = saturation
        self.rcond = rcond
        self._register_mdp(P, R, features)
        # (θ, d) at the end of the last line search: the next forward starts from that θ
        self._cache: tuple[torch.Tensor, torch.Tensor] | None = None
        self._stationary_before: torch.Tensor | None = None
        self._theta_before: torch.Tensor | None = None
        self._reward_before: torch.Tensor | None = None
        self.monotone = bool(monotone)
        self.newton_floor, self.max_backtracks = newton_floor, max_backtracks
        self.register_buffer(
            "rejected_steps", torch.zeros(policy.population_shape, dtype=torch.long)
        )
        self._factor_features(coordinates)

    def _register_mdp(self, P: torch.Tensor, R: torch.Tensor, features: torch.Tensor) -> None:
        """The MDP's buffers in θ's dtype (``P``, ``R`` ``[*M, S, A, S]``, ``features``), the
        ``diverged`` flags ``[*pop]`` and the θ-independent per-step constants: r̄(s, a)
        ``reward_mean``, D(s, s') = p(s'|s, a₀) − p(s'|s, a₁) ``action_difference`` of the
        logit-coordinate closed forms (two actions, else ``None``), and ``union_ok``: whether
        the chain on the union of the supports of p(·|s, a) has a single recurrent class —
        which is that of P_π for every policy with π > 0 everywhere (the support of P_π is then
        that union)."""
        policy = self.actor_network
        dtype = policy.theta.dtype
        self.register_buffer("P", P.to(dtype))
        self.register_buffer("R", R.to(dtype))
        self.register_buffer("features", features.to(dtype))
        self.register_buffer("diverged", torch.zeros(policy.population_shape, dtype=torch.bool))
        self.register_buffer("reward_mean", expected_reward(self.P, self.R), persistent=False)
        D = self.P[..., 0, :] - self.P[..., 1, :] if self.P.shape[-2] == 2 else None
        self.register_buffer("action_difference", D, persistent=False)
        union = (self.P > 0).any(-2).to(dtype)
        self.register_buffer("union_ok", reachability(union).all(-2).any(-1), persistent=False)

    def _factor_features(self, coordinates: str) -> None:
        """The feature tables' factors a SigmoidPolicy's logit coordinates use:
        ``features_pinv`` (Φ⁺, for the projection of a saturated step) and, for square features
        with cond < 1e10 unless ``coordinates="theta"``, their LU factors (``features_lu``,
        ``features_piv``; ``None`` otherwise); refused where ``saturation="clip"`` with the
        pseudo-Newton metric or ``coordinates="logit"`` needs them and they are not there."""
        feats = self.features
        sigmoid = isinstance(self.actor_network, SigmoidPolicy)
        self.features_pinv = torch.linalg.pinv(feats) if sigmoid else None
        self.features_lu = self.features_piv = None
        S, n = feats.shape[-2], feats.shape[-1]
        if sigmoid and S == n and coordinates != "theta":
            cond = torch.linalg.cond(feats)
            if bool((cond < 1e10).all()):
                self.features_lu, self.features_piv = torch.linalg.lu_factor(feats)
        if self.saturation == "clip" and self.metric == "newton" and self.features_lu is None:
            raise ValueError(
                "saturation: 'clip' with the pseudo-Newton metric needs square, well-conditioned "
                f"features (logit coordinates); got features {tuple(feats.shape)}"
            )
        if coordinates == "logit" and self.features_lu is None:
            raise ValueError(
                "coordinates: 'logit' needs a SigmoidPolicy with square, well-conditioned features "
                f"(cond < 1e10); got features {tuple(feats.shape)}"
            )

    def _probs(self, features: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """π ``[..., S, A]`` for a feature table and ``theta[..., n]`` (no scores; with
        ``saturation="clip"`` at the clipped logits)."""
        if self.saturation == "clip":
            u = (features * theta.unsqueeze(-2)).sum(-1).clamp(-self.logit_bound, self.logit_bound)
            return torch.stack([torch.sigmoid(u), torch.sigmoid(-u)], -1)
        return self.actor_network.log_probs(features, theta.unsqueeze(-2)).exp()

    def _free(self, theta: torch.Tensor) -> torch.Tensor | None:
        """``[..., S]`` True where the logit's clip has derivative 1 (``saturation="clip"``),
        ``None`` otherwise."""
        if self.saturation != "clip":
            return None
        u = (self.features * theta.unsqueeze(-2)).sum(-1)
        return u.abs() <= self.logit_bound

    def _single_class(self, pi: torch.Tensor) -> torch.Tensor:
        """True where the chain of ``pi`` has one recurrent class; the reachability closure is
        only computed for learners with some π(a|s) = 0 (exactly), the others use ``union_ok``."""
        positive = (pi > 0).flatten(-2).all(-1)
        ok = self.union_ok.expand(positive.shape)
        if bool(positive.all()):
            return ok
        chains = policy_chain(self.P, pi, validate=False)
        return torch.where(positive, ok, has_unique_recurrent_class(chains, validate=False))

    def _analyze(self) -> tuple[TensorDict | dict, torch.Tensor, torch.Tensor]:
        """Returns ``(analysis, ∇R[..., n], direction G⁺∇R[..., n])`` in θ coordinates; the
        analysis holds at least ``stationary`` and ``average_reward``."""
        policy = self.actor_network
        key = METRICS[self.metric]
        natural = (key,) if self.metric in _NATURAL else ()
        with torch.no_grad():
            # learners that diverged are analysed at θ = 0 and get a zero step
            theta = policy.theta.detach()
            pi = self._probs(self.features, torch.nan_to_num(theta))
            healthy = torch.isfinite(theta).all(-1) & self._single_class(pi)
            self.diverged |= ~healthy
            if bool(self.diverged.any()):
                theta = torch.where(self.diverged.unsqueeze(-1), torch.zeros_like(theta), theta)
                pi = self._probs(self.features, theta)
            # d from the last line search when it ended at this very θ (same arithmetic)
            d = None
            cache, self._cache = self._cache, None
            if cache is not None and cache[0].shape == theta.shape and torch.equal(cache[0], theta):
                d = cache[1]
            free = self._free(theta)
            if self.features_lu is None:
                score = policy.table(self.features, theta)[1]
                if free is not None:
                    score = score * free[..., None, None].to(score.dtype)
                out = analyze(
                    self.P,
                    self.R,
                    pi,
                    score,
                    rcond=self.rcond,
                    natural=natural,
                    check=False,
                    validate=False,
                    stationary=d,
                    lsd=self.metric == "nsg",
                )
                grad = out["policy_gradient"]
                if self.metric == "newton":
                    return out, grad, self._newton(theta, grad, pi, out["stationary"])
                return out, grad, out[key]
            # Logit coordinates u = Φθ (Φ square, invertible). The natural gradient is invariant
            # under the reparameterization: w_θ = Φ⁻¹ w_u, and ∇_θR = Φᵀ ∇_uR. In u coordinates
            # F̄_a is diagonal and the ill-conditioning of saturated states is a column scaling;
            # the closed forms of the sigmoid policy's score in these coordinates
            # (torchrl_nsg.exact.analysis.sigmoid_logit_terms) give every quantity with one
            # elimination of the chain.
            S = self.features.shape[-2]
            out = sigmoid_logit_terms(
                self.P,
                self.reward_mean,
                pi,
                stationary=d,
                natural=natural,
                hessian=self.metric == "newton",
                free=free,
                rcond=self.rcond,
                action_difference=self.action_difference,
            )
            grad = torch.einsum("...sk,...s->...k", self.features, out["grad"])
            if self.metric == "identity":
                return out, grad, grad
            if self.metric == "newton":
                feats = self.features
                H = feats.transpose(-1, -2) @ out["hessian"] @ feats
                w = pseudo_newton_solve(H, grad.expand(H.shape[:-1]), self.newton_floor)[0]
                return out, grad, w
            w_u = out[key]
            batch = torch.broadcast_shapes(w_u.shape[:-1], self.features_lu.shape[:-2])
            LU = self.features_lu.expand(*batch, S, S)
            piv = self.features_piv.expand(*batch, S)
            w = torch.linalg.lu_solve(LU, piv, w_u.expand(*batch, S).unsqueeze(-1)).squeeze(-1)
            return out, grad, w

    def _newton(
        self, theta: torch.Tensor, grad: torch.Tensor, pi: torch.Tensor, d: torch.Tensor
    ) -> torch.Tensor:
        """Pseudo-Newton direction (-H̃)⁻¹∇R with the Hessian of R at ``theta`` (θ coordinates;
        the spectral modification is not reparameterization invariant).

        For a :class:`SigmoidPolicy` the Hessian is ``Φᵀ H_u Φ`` with the analytic logit
        Hessian of :func:`torchrl_nsg.exact.analysis.sigmoid_logit_hessian` (two solves per
        learner); other policies use double back-propagation (n backward passes)."""
        policy = self.actor_network
        if isinstance(policy, SigmoidPolicy):
            H_u = sigmoid_logit_hessian(self.P, self.R, pi, d, validate=False)
            feats = self.features
            H = feats.transpose(-1, -2) @ H_u @ feats
        else:
            H = hessian(
                self.P,
                self.R,
                lambda th: policy.table(self.features, th)[0],
                theta,
                validate=False,
            )
        return pseudo_newton_solve(H, grad.expand(H.shape[:-1]), self.newton_floor)[0]

    def forward(self, tensordict: TensorDictBase | None = None) -> TensorDict:
        out, grad, w = self._analyze()
        bad = ~torch.isfinite(w).all(-1) | ~torch.isfinite(out["average_reward"])
        self.diverged |= bad.expand(self.diverged.shape)
        if self.step_rule == "metric_length":
            # at a stationary point (∇R = 0 to rounding) the unit direction is undefined: no step
            unit = w / (grad * w).sum(-1, keepdim=True).clamp_min(0).sqrt()
            w = torch.where(torch.isfinite(unit), unit, torch.zeros_like(unit))
        w = torch.where(self.diverged.unsqueeze(-1), torch.zeros_like(w), w)
        theta = self.actor_network.theta
        self._theta_before = theta.detach().clone()
        self._reward_before = out["average_reward"].detach().expand(self.diverged.shape)
        self._stationary_before = out["stationary"].detach()
        loss = -(theta * w.detach()).sum()
        return TensorDict(
            {
                "loss_actor": loss,
                "average_reward": out["average_reward"],
                "grad_norm": grad.norm(dim=-1),
                "direction_norm": w.norm(dim=-1),
                "diverged": self.diverged.clone(),
                "rejected_steps": self.rejected_steps.clone(),
            },
            batch_size=[],
        )

    @torch.no_grad()
    def after_step(self) -> None:
        """Project θ so that every logit satisfies |θᵀφ(s)| ≤ ``logit_bound``.

        With θ₀ the parameters of the last ``forward`` and θ₁ the optimizer's result, the new
        logits are clip(u₀ + Φ(θ₁ − θ₀)) and θ = θ₀ + Φ⁺(clip(·) − u₀): the correction is computed
        from bounded quantities (no cancellation even for enormous natural-gradient steps near
        saturation), exact when Φ is square and invertible, and learners whose logits stay inside
        keep θ₁ exactly. States at the bound stay there while the others keep learning. Only for
        :class:`SigmoidPolicy` (otherwise only the divergence check runs). A learner whose step
        produced NaN is restored to θ₀ and marked ``diverged``.
        """
        theta = self.actor_network.theta
        t0, self._theta_before = self._theta_before, None
        if t0 is None:
            return
        if (
            self.logit_bound is not None
            and self.features_pinv is not None
            and self.saturation == "project"
        ):
            u0 = torch.einsum("...sk,...k->...s", self.features, t0)
            du = torch.einsum("...sk,...k->...s", self.features, theta - t0)
            target = (u0 + du).clamp(-self.logit_bound, self.logit_bound)
            # a logit already at the bound (to rounding) that is pushed outward stays as it is:
            # no re-snapping by rounding-level corrections, so a learner with every logit there
            # has an exactly zero step (a fixed point)
            near = (u0.abs() - self.logit_bound).abs() <= 1e-12 * self.logit_bound
            at_bound = near & (u0 * du > 0)
            target = torch.where(at_bound, u0, target)
            outside = ((u0 + du).abs() > self.logit_bound).any(-1)
            if bool(outside.any()):
                projected = t0 + torch.einsum("...ks,...s->...k", self.features_pinv, target - u0)
                theta.copy_(torch.where(outside.unsqueeze(-1), projected, theta))
        bad = ~torch.isfinite(theta).all(-1)
        if bool(bad.any()):  # contain: restore the learner, stop it, report it
            self.diverged |= bad
            theta.copy_(torch.where(bad.unsqueeze(-1), t0, theta))
        if self.monotone and self._reward_before is not None:
            self._backtrack(theta, t0, self._reward_before)
        self._reward_before = None

    def _flat_tables(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(P[N, S, A, S], r̄[N, S, A], features[N, S, ...])`` over the flattened population
        (views when every learner has its own MDP, copies when it is shared)."""
        pop = tuple(self.diverged.shape)
        nf = len(self.actor_network.feature_shape) + 1
        P, rbar, feats = self.P, self.reward_mean, self.features
        return (
            P.expand(*pop, *P.shape[-3:]).reshape(-1, *P.shape[-3:]),
            rbar.expand(*pop, *rbar.shape[-2:]).reshape(-1, *rbar.shape[-2:]),
            feats.expand(*pop, *feats.shape[-nf:]).reshape(-1, *feats.shape[-nf:]),
        )

    def _reward(self, theta: torch.Tensor) -> torch.Tensor:
        """Exact R at ``theta[*pop, n]`` -> ``[*pop]``."""
        pi = self._probs(self.features, theta)
        d = stationary_distribution(
            policy_chain(self.P, pi, validate=False), check=False, validate=False
        )
        return torch.einsum("...s,...sa,...sa->...", d, pi, self.reward_mean)

    def _backtrack(self, theta: torch.Tensor, t0: torch.Tensor, R0: torch.Tensor) -> None:
        """Halve each learner's step until the exact R does not decrease (at most
        ``max_backtracks`` times; then the step is rejected and counted in ``rejected_steps``).

        Each halving re-evaluates only the learners not yet accepted. The stationary
        distributions at the final θ are kept for the next ``forward`` (which starts there)."""
        pop, n = R0.shape, theta.shape[-1]
        S = self.P.shape[-1]
        step = (theta - t0).reshape(-1, n)
        t0f, R0f = t0.reshape(-1, n), R0.reshape(-1)
        P, rbar, feats = self._flat_tables()
        t = torch.ones(R0f.shape, dtype=theta.dtype, device=theta.device)
        accepted = torch.zeros(R0f.shape, dtype=torch.bool, device=theta.device)
        tol = 1e-12 * (R0f.abs() + 1.0)
        d_before = self._stationary_before
        d_final = (
            d_before.expand(*pop, S).reshape(-1, S).clone()
            if d_before is not None
            else torch.zeros(R0f.shape[0], S, dtype=theta.dtype, device=theta.device)
        )
        for _ in range(self.max_backtracks + 1):
            idx = (~accepted).nonzero().squeeze(-1)
            if idx.numel() == accepted.numel():  # everyone: no gathers
                cand = t0f + t.unsqueeze(-1) * step
                P_k, rbar_k, feats_k = P, rbar, feats
            else:
                cand = t0f[idx] + t[idx].unsqueeze(-1) * step[idx]
                P_k, rbar_k, feats_k = P[idx], rbar[idx], feats[idx]
            pi = self._probs(feats_k, cand)
            d = stationary_distribution(
                policy_chain(P_k, pi, validate=False), check=False, validate=False
            )
            R_c = torch.einsum("...s,...sa,...sa->...", d, pi, rbar_k)
            ok = R_c >= R0f[idx] - tol[idx]
            accepted[idx[ok]] = True
            d_final[idx[ok]] = d[ok]
            if bool(accepted.all()):
                break
            t = torch.where(accepted, t, 0.5 * t)
        t = torch.where(accepted, t, torch.zeros_like(t))
        self.rejected_steps += (~accepted).long().reshape(pop)
        theta.copy_(t0 + t.reshape(pop).unsqueeze(-1) * (theta - t0))
        if d_before is not None:
            self._cache = (theta.detach().clone(), d_final.reshape(*pop, S))
