"""Markov-chain primitives: reachability, ergodicity, stationary distributions, limiting matrices.

All functions accept arbitrary leading batch dims ``[...]`` and work in the dtype they are given
(float64 is what the exact layer uses).
"""

from __future__ import annotations

import math

import torch

from torchrl_nsg import _markov_base
from torchrl_nsg._validation import checked
from torchrl_nsg.exact import _checks

__all__ = [
    "fundamental_solve",
    "has_unique_recurrent_class",
    "is_ergodic",
    "limiting_matrix",
    "reachability",
    "stationary_distribution",
]


#: The support routines live in the package's base (pure torch, so that
#: :mod:`torchrl_nsg._validation` can check ergodicity); here they get input checks.
reachability = checked(_checks.check_support_args)(_markov_base.reachability)
has_unique_recurrent_class = checked(_checks.check_support_args)(
    _markov_base.has_unique_recurrent_class
)
is_ergodic = checked(_checks.check_support_args)(_markov_base.is_ergodic)


def _batch_last(M: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
    """``M[..., S, K]`` -> a contiguous copy ``[S, K, B]`` (B = prod of the batch dims) and the
    batch shape. With the batch innermost, every slice the eliminations touch is a block of
    contiguous rows, so each elimination step is a few vectorized in-place kernels."""
    batch = M.shape[:-2]
    flat = M.detach().reshape(-1, *M.shape[-2:])
    if flat.shape[0] == 1:
        # a single chain is padded to two, so that every learner goes through the same
        # (vectorized) kernels and a batched result equals the unbatched one bit for bit
        flat = flat.expand(2, *flat.shape[1:])
    # always a copy: the eliminations are in place
    return flat.permute(1, 2, 0).clone(memory_format=torch.contiguous_format), batch


def _gth(P: torch.Tensor) -> torch.Tensor:
    """Grassmann–Taksar–Heyman state reduction; no subtractions, so small d(s) keep full relative
    precision. ``P[..., S, S]`` (one recurrent class, transient states allowed) -> ``d[..., S]``.
    Not differentiable.

    State ``n`` is eliminated (censored) from the chain on ``{0..n}``; its exit mass
    ``s_n = Σ_{j<n} A[n, j]`` is computed as a sum, never as ``1 - A[n, n]``. Back substitution
    ``x_n = Σ_{i<n} x_i A[i, n] / s_n`` is kept at ``max x ≤ 1`` by rescaling the earlier entries
    whenever ``x_n`` would exceed 1, so nothing overflows. ``s_n = 0`` (exactly, structural zeros
    stay zero without subtractions) means ``n`` cannot reach ``{0..n-1}``: those states are then
    transient, and the rescaling sets them to exactly 0.

    The work is done on a batch-innermost copy ``A[S, S, B]`` (see :func:`_batch_last`) with
    in-place updates, in the same arithmetic as the textbook loop.
    """
    A, batch = _batch_last(P)
    S, B = A.shape[0], A.shape[-1]
    tiny = torch.finfo(A.dtype).tiny
    exit_mass = torch.ones(S, B, dtype=A.dtype, device=A.device)  # s_n
    for n in range(S - 1, 0, -1):
        s = A[n, :n].sum(0)  # [B]
        exit_mass[n] = s
        row = A[n, :n] / s.clamp_min(tiny)  # exit distribution (0 if s = 0), [n, B]
        A[:n, :n].addcmul_(A[:n, n : n + 1], row.unsqueeze(0))
    x = torch.zeros(S, B, dtype=A.dtype, device=A.device)
    x[0] = 1.0
    one = torch.ones(B, dtype=A.dtype, device=A.device)
    for j in range(1, S):
        num = (x[:j] * A[:j, j]).sum(0)
        s = exit_mass[j]
        big = num > s  # x_j = num / s > 1 (or s = 0): rescale so that x_j = 1
        scale = torch.where(big, s / num.clamp_min(tiny), one)
        x[:j] *= scale
        x[j] = torch.where(big, one, num / s.clamp_min(tiny))
    x = x / x.sum(0, keepdim=True)
    return x[:, : math.prod(batch)].T.reshape(*batch, S)


def _reduction_solve(P: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``(I - P) x = b`` with ``x[..., 0, :] = 0`` by GTH state reduction, for a stochastic
    irreducible ``P[..., S, S]`` and a consistent ``b[..., S, k]`` (``dᵀb = 0``). Not
    differentiable.

    Each equation is used in the form ``Σ_{j≠i} P_ij (x_i - x_j) = b_i``, which needs only the
    off-diagonal entries (``1 - P_ii`` is never formed). Eliminating the last state gives the same
    form on the remaining states, with GTH's weights ``P_ij + P_in P_nj / s_n`` and
    ``b_i + P_in b_n / s_n`` (``s_n = Σ_{j<n} P_nj``), so a nearly decomposable chain (e.g.
    self-loops of probability 1 - 1e-22, where ``I - P + 1dᵀ`` is singular in float64) is solved
    as accurately as a well-mixing one. Batch-innermost and in place, as :func:`_gth`.
    """
    batch = torch.broadcast_shapes(P.shape[:-2], b.shape[:-2])
    S, k = P.shape[-1], b.shape[-1]
    A, _ = _batch_last(P.expand(*batch, S, S))
    bb, _ = _batch_last(b.expand(*batch, S, k))  # [S, k, B]
    B = A.shape[-1]
    tiny = torch.finfo(A.dtype).tiny
    exit_mass = torch.ones(S, B, dtype=A.dtype, device=A.device)  # s_n
    for n in range(S - 1, 0, -1):
        s = A[n, :n].sum(0).clamp_min(tiny)  # [B]
        exit_mass[n] = s
        col = A[:n, n : n + 1]  # P_in, [n, 1, B]
        A[:n, :n].addcmul_(col, (A[n, :n] / s).unsqueeze(0))
        bb[:n].addcmul_(col, (bb[n] / s).unsqueeze(0))
    x = torch.zeros_like(bb)
    for n in range(1, S):
        acc = (A[n, :n].unsqueeze(1) * x[:n]).sum(0)  # Σ_{j<n} P_nj x_j, [k, B]
        x[n] = (bb[n] + acc) / exit_mass[n]
    return x[..., : math.prod(batch)].permute(2, 0, 1).reshape(*batch, S, k)


@checked(_checks.check_fundamental_solve_args)
def fundamental_solve(P: torch.Tensor, d: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``(I - P + 1 dᵀ) x = rhs`` for ``P[..., S, S]``, ``d[..., S]``, ``rhs[..., S, k]``.

    For an ergodic chain with stationary ``d`` the matrix is nonsingular; if ``dᵀ rhs = 0`` and
    ``d`` is stationary for ``P``, the solution satisfies ``dᵀx = 0`` and ``(I - P) x = rhs``.

    The value is computed by GTH state reduction (see :func:`_reduction_solve`) as
    ``x = y - 1 dᵀy + 1 dᵀrhs`` with ``(I - P) y = rhs - 1 dᵀrhs``, which stays accurate for
    nearly decomposable chains (saturated policies); when an input requires grad the derivatives
    are those of the dense solve (which does need ``I - P + 1dᵀ`` to be numerically nonsingular).
    """
    with torch.no_grad():
        dd, bb = d.detach().unsqueeze(-1), rhs.detach()
        c = (dd * bb).sum(-2, keepdim=True)  # dᵀrhs, [..., 1, k]
        y = _reduction_solve(P, bb - c)
        x = y - (dd * y).sum(-2, keepdim=True) + c
    if torch.is_grad_enabled() and any(t.requires_grad for t in (P, d, rhs)):
        S = P.shape[-1]
        eye = torch.eye(S, dtype=P.dtype, device=P.device)
        M = eye - P + d.unsqueeze(-2).expand(P.shape)
        x_solve = torch.linalg.solve(M, rhs)
        x = x + (x_solve - x_solve.detach())
    return x


@checked(_checks.check_stationary_args)
def stationary_distribution(P_pi: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """Stationary distribution ``d[..., S]`` of the chain ``P_pi[..., S, S]`` (eq 2.2: dᵀP = dᵀ).

    The value comes from the GTH algorithm (accurate in relative terms also for d(s) ~ 1e-9 and far
    below); when ``P_pi`` requires grad, the derivatives (of any order) are those of the linear
    solve ``dᵀ(I - P + 11ᵀ) = 1ᵀ``, which defines the same function, so autograd (Hessians
    included) works while the value keeps GTH's accuracy. (Derivatives therefore need that matrix
    to be numerically nonsingular: a nearly decomposable chain, e.g. two self-loops of
    probability 1 - 1e-22, has an exact value but no derivatives.) Transient states get d = 0.

    Raises:
        ValueError: ``P_pi`` has more than one recurrent class (no unique stationary distribution),
            when ``check`` is true.
    """
    if P_pi.shape[-1] != P_pi.shape[-2]:
        raise ValueError(f"P_pi: expected [..., S, S], got {tuple(P_pi.shape)}")
    if check:
        ok = has_unique_recurrent_class(P_pi.detach())
        if not bool(ok.all()):
            bad = (~ok).nonzero()[:5].tolist()
            raise ValueError(
                "P_pi: chain has more than one recurrent class, so its stationary distribution is "
                f"not unique (first failing batch indices: {bad})"
            )
    d = _gth(P_pi)
    if P_pi.requires_grad and torch.is_grad_enabled():
        S = P_pi.shape[-1]
        eye = torch.eye(S, dtype=P_pi.dtype, device=P_pi.device)
        M = eye - P_pi + 1.0
        ones = torch.ones(P_pi.shape[:-1], dtype=P_pi.dtype, device=P_pi.device)
        d_solve = torch.linalg.solve(M.transpose(-1, -2), ones.unsqueeze(-1)).squeeze(-1)
        d = d + (d_solve - d_solve.detach())
    return d


@checked(_checks.check_limiting_matrix_args)
def limiting_matrix(P: torch.Tensor, squarings: int = 64) -> torch.Tensor:
    """Cesàro limit ``P* = lim_N (1/N) Σ_k P^k`` of ``P[..., S, S]`` (multichain and periodic chains
    allowed), as ``lim_k ((I + P)/2)^k`` by repeated squaring: the lazy chain has the same recurrent
    classes and stationary distributions and is aperiodic. ``2^squarings`` steps of the lazy chain
    resolve spectral gaps down to ~1e-17. Rows are renormalized after each squaring.

    Used for gains of deterministic policies, whose chains may have several recurrent classes.
    """
    S = P.shape[-1]
    M = 0.5 * (P + torch.eye(S, dtype=P.dtype, device=P.device))
    for _ in range(squarings):
        M = M @ M
        M = M / M.sum(-1, keepdim=True)
    return M
