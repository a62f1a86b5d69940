"""Safeguards of an actor step in the logits: a step-length cap and a box |Φθ| ≤ bound.

Beyond the thesis (it prints no update rule for ch. 5.5): a sampled natural-gradient step on a
logistic policy with square invertible features Φ (the random MDPs of ch. 5.5.1) is

1. shortened to ‖Δθ‖₂ ≤ ``max_step`` (a trust region against the huge estimates of poorly
   conditioned regressions), then
2. kept in the box |u| ≤ ``max_logit`` of the logits u = Φθ (θ = Φ⁻¹ clamp(u)), so that every
   action keeps being explored.

Clipping after the step (``active_set=False``) is not an ascent step under a dense metric G: the
natural step G⁻¹g moves the free logits in a direction that is only right together with the move
of the saturated ones, which the clip discards. ``active_set=True`` first takes the step of a
projected Newton method (Bertsekas 1982): logits at the bound whose metric gradient
g_u = G_u Δu points outward are held (Δu_A = 0) and the free ones take the natural step
restricted to them (G_FF Δu_F = g_F), with G_u = Φ⁻ᵀ G Φ⁻¹ in the logits. Without a metric (NTD:
Σψψᵀ is diagonal in the logits of a logistic policy, ψ_u(s, a) = (a − π(1|s)) e_s) the held
coordinates are only zeroed. See docs/design.md, *Model-free NSG*.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["LogitBox"]


class LogitBox:
    """The cap and the box of one population (module docstring).

    Args:
        features: Φ ``[*pop, S, S]``, square and invertible (u = Φθ).
        max_step: the cap on ‖Δθ‖₂ per learner and step.
        max_logit: the box |u| ≤ ``max_logit``.
        active_set: restrict the step to the free logits first (:meth:`free_step`).

    ``clipped [*pop]`` counts the steps after which a learner's logits were clipped.

    Examples:
        >>> import torch
        >>> box = LogitBox(torch.eye(2).expand(3, 2, 2), max_step=1.0, max_logit=0.7)
        >>> before = torch.zeros(3, 2)
        >>> theta = torch.tensor([[0.3, 0.4], [3.0, 4.0], [1.5, 0.0]])
        >>> box.apply(theta, before)  # in place: capped to length 1, then clipped to |u| <= 0.7
        >>> theta
        tensor([[0.3000, 0.4000],
                [0.6000, 0.7000],
                [0.7000, 0.0000]])
        >>> box.clipped.tolist()
        [0, 1, 1]
    """

    def __init__(
        self, features: torch.Tensor, max_step: float, max_logit: float, active_set: bool = False
    ) -> None:
        self.features, self.max_step, self.max_logit = features, max_step, max_logit
        self.active_set = active_set
        self.features_inv = torch.linalg.inv(features) if active_set else None
        self.clipped = torch.zeros(features.shape[:-2], dtype=torch.long)

    @torch.no_grad()
    def free_step(
        self, step: torch.Tensor, theta_before: torch.Tensor, metric: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The active-set step of a natural step Δθ ``[*pop, d]`` taken from ``theta_before``:
        in the logits, the coordinates at the bound whose metric gradient g_u = G_u Δu points
        outward are held and the free ones take Δu_F + G_FF⁺G_FA Δu_A (the solution of
        G_FF Δu_F = g_F); G_u = Φ⁻ᵀ Ā Φ⁻¹ with Ā = ``metric`` ``[*pop, d, d]`` or, without one,
        diagonal (the step is Δu with the held coordinates zeroed). Needs ``active_set``."""
        feats, finv = self.features, self.features_inv
        u0 = (feats @ theta_before.unsqueeze(-1)).squeeze(-1)
        du = (feats @ step.unsqueeze(-1)).squeeze(-1)
        Gu = None if metric is None else finv.transpose(-1, -2) @ metric.to(du.dtype) @ finv
        gu = du if Gu is None else (Gu @ du.unsqueeze(-1)).squeeze(-1)
        held = (u0.abs() >= self.max_logit * (1.0 - 1e-9)) & (gu * u0 > 0)
        if not bool(held.any()):
            return step
        if Gu is not None:
            free = (~held).to(du.dtype)
            GFF = Gu * free.unsqueeze(-1) * free.unsqueeze(-2) + torch.diag_embed(held.to(du.dtype))
            rhs = (Gu @ (du * held).unsqueeze(-1)).squeeze(-1) * free
            x = (torch.linalg.pinv(GFF, hermitian=True) @ rhs.unsqueeze(-1)).squeeze(-1)
            du = du + x
        du = torch.where(held, 0.0, du)
        return (finv @ du.unsqueeze(-1)).squeeze(-1)

    @torch.no_grad()
    def apply(
        self, theta: torch.Tensor, theta_before: torch.Tensor, metric: torch.Tensor | None = None
    ) -> None:
        """Replace the step ``theta − theta_before`` (``[*pop, d]``, ``theta`` in place) by its
        safeguarded form: the active-set restriction (with ``active_set``, ``metric`` as in
        :meth:`free_step`), the cap ‖Δθ‖ ≤ ``max_step``, then the box |Φθ| ≤ ``max_logit``."""
        step = theta - theta_before
        if self.active_set:
            step = self.free_step(step, theta_before, metric)
        norm = step.norm(dim=-1, keepdim=True)
        scale = torch.where(norm > self.max_step, self.max_step / norm.clamp_min(1e-300), 1.0)
        theta.copy_(theta_before + scale * step)
        feats = self.features
        u = (feats @ theta.unsqueeze(-1)).squeeze(-1)
        over = (u.abs() > self.max_logit).any(-1)
        if over.any():
            uc = u.clamp(-self.max_logit, self.max_logit)
            fixed = torch.linalg.solve(feats[over], uc[over].unsqueeze(-1)).squeeze(-1)
            theta[over] = fixed
            self.clipped += over.long()

    def step_hook(
        self, theta: torch.Tensor, metric: Callable[[], torch.Tensor] | None = None
    ) -> tuple[Callable[[], None], Callable[[], torch.Tensor]]:
        """A hook to run after every update of ``theta`` ``[*pop, d]`` (changed in place): it
        :meth:`apply` s the box to the step since its previous call (the first from ``theta``'s
        value now), with ``metric()`` as the active set's metric where ``active_set`` and
        ``metric`` is given (e.g. :meth:`~torchrl_nsg.objectives.nsg.NSGLoss.metric`). Returns
        the hook and a function that returns the start θ of the next step.

        Examples:
            >>> import torch
            >>> box = LogitBox(torch.eye(2).expand(1, 2, 2), max_step=1.0, max_logit=0.7)
            >>> theta = torch.zeros(1, 2)
            >>> hook, start = box.step_hook(theta)
            >>> theta += torch.tensor([[3.0, 4.0]])
            >>> hook()
            >>> theta, start()
            (tensor([[0.6000, 0.7000]]), tensor([[0.6000, 0.7000]]))
        """
        before = [theta.detach().clone()]

        @torch.no_grad()
        def hook() -> None:
            G = metric() if self.active_set and callable(metric) else None
            self.apply(theta, before[0], G)
            before[0] = theta.detach().clone()

        return hook, lambda: before[0]
