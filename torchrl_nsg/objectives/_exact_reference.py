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

from torchrl_nsg._validation import _check_finite, check_features, check_transition_tensor
from torchrl_nsg.exact import analyze
from torchrl_nsg.modules.finite_policies import FinitePolicy

__all__ = ["ExactReference", "angle_degrees"]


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


class ExactReference:
    """A finite MDP ``(P, R, features)`` to evaluate the exact ∇R of ``policy`` on demand."""

    def __init__(
        self, policy: FinitePolicy, P: torch.Tensor, R: torch.Tensor, features: torch.Tensor
    ) -> None:
        check_transition_tensor("P", P)
        if not torch.is_tensor(R) or R.shape[-3:] != P.shape[-3:]:
            shape = tuple(R.shape) if torch.is_tensor(R) else type(R).__name__
            raise ValueError(f"R: expected trailing shape {tuple(P.shape[-3:])}, got {shape}")
        _check_finite("R", R)
        S, A = P.shape[-3], P.shape[-2]
        if A != policy.n_actions:
            raise ValueError(f"P: {A} actions, the policy has {policy.n_actions}")
        if len(policy.feature_shape) == 1:
            check_features("features", features, S, policy.feature_shape[0])
        else:
            _check_finite("features", features)
            nf = len(policy.feature_shape)
            if features.ndim < 1 + nf or features.shape[-1 - nf :] != (S, *policy.feature_shape):
                raise ValueError(
                    f"features: expected a table [..., {S}, *{tuple(policy.feature_shape)}], "
                    f"got {tuple(features.shape)}"
                )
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
