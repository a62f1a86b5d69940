"""Exact policy-gradient reference attached to a loss: ∇R at the current policy, and angles to it.

A loss holding an :class:`ExactReference` reports ``angle_to_exact`` (degrees) between its
estimate and the exact ∇R (eq 2.8, :func:`torchrl_nsg.exact.analyze`) evaluated at the policy's
*current* θ, as the thesis's fig 4.3 measures estimators.

Shapes: ``P, R [..., S, A, S]`` (broadcastable against the policy's population, e.g.
``[*pop, S, A, S]`` or one shared ``[S, A, S]``), ``features [..., S, *feature_shape]``.
"""

from __future__ import annotations

import math

import torch

from torchrl_nsg._validation import check_features, check_finite_tensor, check_transition_tensor
from torchrl_nsg.exact import analyze
from torchrl_nsg.modules.finite_policies import FinitePolicy
from torchrl_nsg.modules.score_policy import ScorePolicy

__all__ = ["ExactReference", "ExactReferenceHooks", "angle_degrees", "exact_reference_policy"]


def angle_degrees(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between ``a[..., n]`` and ``b[..., n]`` (broadcast) -> ``[...]``.

    NaN where either vector is zero or not finite.
    """
    a, b = torch.broadcast_tensors(a.detach(), b.detach().to(a.dtype))
    na, nb = a.norm(dim=-1), b.norm(dim=-1)
    cos = (a * b).sum(-1) / (na * nb)
    ok = (na > 0) & (nb > 0) & torch.isfinite(cos)
    ang = torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))
    return torch.where(ok, ang, torch.full_like(ang, math.nan))


def exact_reference_policy(policy: ScorePolicy) -> FinitePolicy:
    """``policy`` when it can tabulate π and ψ (a :class:`FinitePolicy`), as an exact reference
    (P, R, features) needs; otherwise a ValueError naming ``P``.

    Examples:
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> exact_reference_policy(SigmoidPolicy(2)).n_actions
        2
    """
    if not isinstance(policy, FinitePolicy):
        raise ValueError(
            "P: an exact reference (P, R, features) needs a FinitePolicy, whose π and ψ tables "
            f"the exact layer evaluates; the actor is a {type(policy).__name__}"
        )
    return policy


class ExactReference:
    """A finite MDP ``(P, R, features)`` to evaluate the exact ∇R of ``policy`` on demand."""

    def __init__(
        self, policy: FinitePolicy, P: torch.Tensor, R: torch.Tensor, features: torch.Tensor
    ) -> None:
        check_transition_tensor("P", P)
        if not torch.is_tensor(R) or R.shape[-3:] != P.shape[-3:]:
            shape = tuple(R.shape) if torch.is_tensor(R) else type(R).__name__
            raise ValueError(f"R: expected trailing shape {tuple(P.shape[-3:])}, got {shape}")
        check_finite_tensor("R", R)
        S, A = P.shape[-3], P.shape[-2]
        if A != policy.n_actions:
            raise ValueError(f"P: {A} actions, the policy has {policy.n_actions}")
        if len(policy.feature_shape) == 1:
            check_features("features", features, S, policy.feature_shape[0])
        else:
            nf, want = len(policy.feature_shape), f"[..., {S}, *{tuple(policy.feature_shape)}]"
            check_finite_tensor("features", features, what=want)
            if features.ndim < 1 + nf or features.shape[-1 - nf :] != (S, *policy.feature_shape):
                raise ValueError(f"features: expected a table {want}, got {tuple(features.shape)}")
        dtype = policy.theta.dtype
        self.P, self.R, self.features = P.to(dtype), R.to(dtype), features.to(dtype)
        self.policy = policy
        self.gradient()  # refuse a reference that cannot be analyzed now, not at forward

    @torch.no_grad()
    def gradient(self) -> torch.Tensor:
        """Exact ∇R ``[*pop, n]`` (eq 2.8) at the policy's current θ."""
        pi, score = self.policy.table(self.features)
        grad = analyze(self.P, self.R, pi, score, natural=())["policy_gradient"]
        return grad.expand(*self.policy.population_shape, grad.shape[-1])

    def report(self, estimate: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"exact_gradient": ∇R [*pop, n], "angle_to_exact": degrees [*pop]}`` for
        ``estimate[*pop, n]`` (the keys :class:`~torchrl_nsg.objectives.lslsd_pg.LSLSDPGLoss`
        reports too)."""
        grad = self.gradient()
        return {"exact_gradient": grad, "angle_to_exact": angle_degrees(estimate, grad)}


class ExactReferenceHooks:
    """``set_exact_reference`` / ``clear_exact_reference`` of a loss that reports exact
    quantities (a mixin placed before the loss's base; GPOMDP, Konda's actor-critic, LSLSD-PG,
    NSG). The reference is a :attr:`_reference_class` built on the loss's ``actor_network``
    (a :class:`FinitePolicy` only); the loss's ``_outputs`` add its keys while one is attached
    (:meth:`_reference_outputs` for ``exact_gradient``/``angle_to_exact``).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import torus
        >>> from torchrl_nsg.objectives import KondaActorCriticLoss
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> m = torus(3, generator=torch.Generator().manual_seed(0))
        >>> loss = KondaActorCriticLoss(SigmoidPolicy(3, theta0=m.theta0))
        >>> [k for k in loss.set_exact_reference(m.P, m.R, m.features).out_keys if "exact" in k]
        ['exact_gradient', 'angle_to_exact']
        >>> loss.clear_exact_reference()
        >>> [k for k in loss.out_keys if "exact" in k]
        []
    """

    #: the class of the attached reference (NSG's also gives the exact G_ι⁺∇R).
    _reference_class: type[ExactReference] = ExactReference
    _reference: ExactReference | None = None

    def set_exact_reference(self, P: torch.Tensor, R: torch.Tensor, features: torch.Tensor):
        """Attach a finite MDP (``P, R [..., S, A, S]``, ``features [..., S, n]``; ``...`` empty
        or broadcasting against the population): ``forward`` then reports the exact quantities
        at the current θ named in the loss's *Output keys* (``exact_gradient`` ∇R, eq 2.8, from
        :func:`torchrl_nsg.exact.analyze`, ``[*pop, d]``, and ``angle_to_exact``, the angle in
        degrees between the estimate and it, ``[*pop]``, for the policy-gradient losses).
        Returns ``self``. A :class:`~torchrl_nsg.modules.FinitePolicy` only (ValueError naming
        ``P`` otherwise)."""
        policy = exact_reference_policy(self.actor_network)
        self._reference = self._reference_class(policy, P, R, features)
        return self

    def clear_exact_reference(self) -> None:
        """Detach the exact reference (no more exact keys in the output)."""
        self._reference = None

    def _reference_outputs(self, estimate: torch.Tensor) -> dict[str, torch.Tensor]:
        """``exact_gradient`` and ``angle_to_exact`` for ``estimate [*pop, d]`` while a
        reference is attached (``{}`` otherwise)."""
        return {} if self._reference is None else self._reference.report(estimate)
