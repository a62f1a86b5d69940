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
    # always a copy (the eliminations are in place), as one 2-D transpose [B, S·K] -> [S·K, B]
    # (ATen's blocked transpose copy, several times faster than a 3-D permuted copy)
    B, S, K = flat.shape
    return flat.reshape(B, S * K).T.contiguous().view(S, K, B), batch


def _eliminate(A: torch.Tensor) -> torch.Tensor:
    """GTH state reduction of ``A[S, S, B]`` (batch innermost, see :func:`_batch_last`), in place:
    states ``S-1, ..., 1`` are eliminated (censored) in turn. Returns the exit masses
    ``s_n = Σ_{j<n} A[n, j]`` ``[S, B]`` (``s_0 = 1``), computed as sums, never as ``1 - A[n, n]``.

    Afterwards row ``n`` of the strict lower triangle and column ``n`` of the strict upper triangle
    hold their values at the time state ``n`` was eliminated (later steps only touch the block of
    the states before ``n``): the factors of :class:`_Factors`. No subtractions, so small entries
    keep full relative precision and structural zeros stay zero."""
    S, B = A.shape[0], A.shape[-1]
    tiny = torch.finfo(A.dtype).tiny
    exit_mass = torch.ones(S, B, dtype=A.dtype, device=A.device)
    for n in range(S - 1, 0, -1):
        s = A[n, :n].sum(0)  # [B]
        exit_mass[n] = s
        row = A[n, :n] / s.clamp_min(tiny)  # exit distribution (0 if s = 0), [n, B]
        A[:n, :n].addcmul_(A[:n, n : n + 1], row.unsqueeze(0))
    return exit_mass


def _gth_back(A: torch.Tensor, exit_mass: torch.Tensor, n_out: int) -> torch.Tensor:
    """GTH back substitution on an eliminated ``A[S, S, B]`` -> ``d[n_out, S]`` (the first
    ``n_out`` batch entries).

    ``x_n = Σ_{i<n} x_i A[i, n] / s_n`` is kept at ``max x ≤ 1`` by rescaling the earlier entries
    whenever ``x_n`` would exceed 1, so nothing overflows. ``s_n = 0`` (exactly) means ``n`` cannot
    reach ``{0..n-1}``: those states are then transient, and the rescaling sets them to exactly 0.
    """
    S, B = A.shape[0], A.shape[-1]
    tiny = torch.finfo(A.dtype).tiny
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
    return x[:, :n_out].T


def _solve_triangular(A: torch.Tensor, B: torch.Tensor, **kwargs) -> torch.Tensor:
    """``torch.linalg.solve_triangular(A, B, **kwargs)`` for ``A[..., S, S]``, ``B[..., S, k]``,
    overwriting ``B`` when it already has the layout the solve would copy it into (column-major
    matrices, batch outermost, the shape of the result): the same LAPACK call on the same data,
    without the copy. ``B`` must be a temporary of the caller."""
    shape = torch.broadcast_shapes(A.shape[:-2], B.shape[:-2]) + B.shape[-2:]
    if B.shape == shape and B.mT.is_contiguous():
        return torch.linalg.solve_triangular(A, B, out=B, **kwargs)
    return torch.linalg.solve_triangular(A, B, **kwargs)


class _Factors:
    """One GTH elimination of ``P[*batch, S, S]`` kept as it ran (``A[S, S, B]``, batch innermost,
    and the exit masses, see :func:`_eliminate`), with solves by ``I - P`` (:meth:`solve`) and by
    ``I - Q`` for the time reversal Q of P (:meth:`solve_reversed_fundamental`).

    Eliminating state ``n`` adds ``A[i, n] b_n / s_n`` to ``b_i`` (``i < n``), so the reduced
    right-hand side solves ``upper · b̃ = b`` with ``upper`` unit upper triangular,
    ``upper[i, n] = -A[i, n] / s_n``; the back substitution ``s_n x_n - Σ_{j<n} A[n, j] x_j = b̃_n``
    (``x_0 = 0``) is ``lower · x = b̃`` with ``lower[n, n] = s_n`` (``lower[0, 0] = 1``) and
    ``lower[n, j] = -A[n, j]``. Same products and sums as the eliminations themselves.

    A single right-hand side per chain (the differential values h) is substituted in place in the
    batch-innermost layout (:meth:`_substitute`: 2|S| vectorized steps, no factor matrices);
    several (the LSD, the Hessian's solve) go through LAPACK's batched triangular solves on both
    factors held in one matrix (:meth:`matrix`, built on first use)."""

    def __init__(self, A: torch.Tensor, exit_mass: torch.Tensor, batch: torch.Size) -> None:
        self.A: torch.Tensor | None = A
        self.exit_mass, self.batch = exit_mass, batch
        self.n_out = math.prod(batch)
        self._matrix: torch.Tensor | None = None

    def matrix(self) -> torch.Tensor:
        """``M[*batch, S, S]`` (row-major): lower triangle with its diagonal = ``lower``, strict
        upper triangle = that of ``upper`` (unit diagonal implied); a triangular solve reads only
        its own triangle."""
        if self._matrix is None:
            A, S, n = self.A, self.A.shape[0], self.n_out
            tiny = torch.finfo(A.dtype).tiny
            s = self.exit_mass[:, :n].T.clamp_min(tiny)  # [B, S]
            M = A.reshape(S * S, -1)[:, :n].T.contiguous().view(n, S, S)  # M[b, i, j] = A[i, j, b]
            # -A everywhere, then the strict upper triangle divided by s_j row by row, in place
            # ((-a)/s = -(a/s) exactly): no full-size quotient and select temporaries
            M.neg_()
            for i in range(S - 1):
                M[:, i, i + 1 :].div_(s[:, i + 1 :])
            M.diagonal(dim1=-2, dim2=-1).copy_(s)
            M[:, 0, 0] = 1.0
            self._matrix = M.reshape(*self.batch, S, S)
        return self._matrix

    def drop_elimination(self) -> None:
        """Build :meth:`matrix` and release the batch-innermost elimination ``A`` it was read
        from: for callers whose remaining solves all have several right-hand sides (which read only
        the matrix), so that the two full-size copies are not alive at once. Single-column solves
        (:meth:`_substitute`) are unavailable afterwards."""
        self.matrix()
        self.A = None

    def _substitute(self, b: torch.Tensor, *, upper: bool) -> torch.Tensor:
        """``upper⁻¹ b`` (``upper=True``) or ``lower⁻¹ b`` for ``b[S, B]`` (batch innermost, in
        place), column by column in the order of LAPACK's unblocked triangular solves."""
        A, S, n = self.A, self.A.shape[0], self.n_out
        if n != A.shape[-1]:
            A = A[..., :n]
        s = self.exit_mass[:, :n].clamp_min(torch.finfo(A.dtype).tiny).unbind(0)
        cols, rows = A.unbind(1), b.unbind(0)  # cols[m] = A[:, m], rows[m] = b[m]
        if upper:  # b[:m] -= upper[:m, m] b_m = -(A[:m, m] / s_m) b_m, m = S-1, ..., 1
            for m in range(S - 1, 0, -1):
                b[:m].addcmul_(cols[m][:m], rows[m] / s[m])
        else:  # b_j /= s_j; b[j+1:] -= lower[j+1:, j] b_j = -A[j+1:, j] b_j, j = 0, ..., S-1
            for j in range(S - 1):
                rows[j].div_(s[j])
                b[j + 1 :].addcmul_(cols[j][j + 1 :], rows[j])
            rows[S - 1].div_(s[S - 1])
        return b

    def solve(self, b: torch.Tensor, *, overwrite: bool = False) -> torch.Tensor:
        """Solve ``(I - P) x = b`` with ``x[..., 0, :] = 0``, for a consistent ``b[..., S, k]``
        (``dᵀb = 0``); batch dims broadcast. Two triangular solves. ``overwrite``: ``b`` is a
        temporary of the caller and the solves may run in it (:func:`_solve_triangular`)."""
        S = self.exit_mass.shape[0]
        if b.shape[-1] == 1 and b.shape[:-2] == self.batch:
            if self.A is None:
                raise RuntimeError("_Factors.solve: one column after drop_elimination")
            x = b.reshape(self.n_out, S).T.contiguous()  # [S, B]
            self._substitute(x, upper=True)
            x[0] = 0.0  # x_0 = 0: state 0's reduced equation is not used
            self._substitute(x, upper=False)
            # batch outermost again: a strided result would send the batched matmuls that read
            # it down a per-learner path
            return x.T.contiguous().view(b.shape)
        M = self.matrix()
        if overwrite:
            bt = _solve_triangular(M, b, upper=True, unitriangular=True)
        else:
            bt = torch.linalg.solve_triangular(M, b, upper=True, unitriangular=True)
            bt = bt.clone() if bt is b else bt
        bt[..., 0, :] = 0.0
        return _solve_triangular(M, bt, upper=False)

    def solve_reversed_fundamental(
        self, d: torch.Tensor, rhs_d: torch.Tensor, *, overwrite: bool = False
    ) -> torch.Tensor:
        """:func:`fundamental_solve` for the time reversal ``Q = diag(d)⁻¹ Pᵀ diag(d)`` of ``P``
        (the backward chain of :func:`torchrl_nsg.exact.log_stationary_derivative`), with the
        right-hand side given scaled by d: ``x`` with ``(I - Q + 1dᵀ) x = rhs`` for
        ``rhs_d = diag(d) rhs`` ``[..., S, k]``; ``d[..., S] > 0`` stationary for ``P`` (hence
        for Q). ``overwrite``: ``rhs_d`` is a temporary of the caller that the solves may run
        in. As :func:`_fundamental_factored`: ``x = y - 1dᵀy + 1dᵀrhs`` with
        ``(I - Q) y = rhs - 1dᵀrhs``, ``y[..., 0, :] = 0``.

        GTH's elimination of ``Q`` is that of ``P`` reversed: censoring commutes with time
        reversal, so after eliminating state ``n`` the reduced ``Q`` is
        ``A_Q[i, j] = d_j A[j, i] / d_i`` with the same exit masses ``s_n``
        (``d_n s_n = Σ_{j<n} d_j A[j, n]`` is the balance of the censored chain). Its factors are
        ``upper_Q = D⁻¹ lowerᵀ D Λ⁻¹`` and ``lower_Q = Λ D⁻¹ upperᵀ D`` (``D = diag(d)``,
        ``Λ = diag(s)``), so ``y = D⁻¹ upperᵀ⁻¹ Z₀ lowerᵀ⁻¹ D b`` (``Z₀`` zeroes row 0): two
        triangular solves with the transposed factors of ``P``, no second elimination. Each
        substitution step is that of the factors of ``Q`` scaled by d, so the result equals the
        elimination of ``Q`` to rounding (relative accuracy in rare states included). The
        scalings are folded in: ``D b = rhs_d - d 1ᵀrhs_d``, ``dᵀy = 1ᵀ(D y)``."""
        MT = self.matrix().mT
        dd = d.unsqueeze(-1)
        c = rhs_d.sum(-2, keepdim=True)  # dᵀrhs
        if overwrite and rhs_d.shape == torch.broadcast_shapes(rhs_d.shape, dd.shape):
            z = rhs_d.addcmul_(dd, c, value=-1.0)  # the caller's temporary: no new buffer
        else:
            z = torch.addcmul(rhs_d, dd, c, value=-1.0)
        z = _solve_triangular(MT, z, upper=True)
        z[..., 0, :] = 0.0
        z = _solve_triangular(MT, z, upper=False, unitriangular=True)  # D y, a temporary
        return torch.addcdiv(c - z.sum(-2, keepdim=True), z, dd, out=z)


def _factorize(
    P: torch.Tensor, *, stationary: bool = False
) -> tuple[torch.Tensor | None, _Factors]:
    """One GTH elimination of ``P[..., S, S]`` serving both the stationary distribution (when
    ``stationary``; ``None`` otherwise) and any number of solves with ``I - P`` and with
    ``I - Q`` for its time reversal Q (:class:`_Factors`, :func:`_fundamental_factored`):
    ``(d[..., S] | None, factors)``. Internal: no checks (the chain must have one recurrent class
    for ``d``, be irreducible for the solves)."""
    A, batch = _batch_last(P)
    exit_mass = _eliminate(A)
    d = _gth_back(A, exit_mass, math.prod(batch)).reshape(*batch, -1) if stationary else None
    return d, _Factors(A, exit_mass, batch)


def _fundamental_factored(factors: _Factors, d: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """:func:`fundamental_solve` from the factors of :func:`_factorize` (same arithmetic; not
    differentiable): ``x = y - 1dᵀy + 1dᵀrhs`` with ``(I - P) y = rhs - 1dᵀrhs``."""
    dd = d.unsqueeze(-1)
    c = (dd * rhs).sum(-2, keepdim=True)
    if rhs.shape[-1] > 1:
        # rhs - 1dᵀrhs written in the column-major layout of the triangular solves, which then
        # run in it (no copy into a solve buffer)
        shape = torch.broadcast_shapes(rhs.shape, c.shape)
        b = torch.empty(*shape[:-2], shape[-1], shape[-2], dtype=rhs.dtype, device=rhs.device).mT
        y = factors.solve(torch.sub(rhs, c, out=b), overwrite=True)
    else:
        y = factors.solve(rhs - c)
    # y - 1dᵀy + 1dᵀrhs in place (y is a temporary of the solve)
    return y.sub_((dd * y).sum(-2, keepdim=True)).add_(c)


def _gth(P: torch.Tensor) -> torch.Tensor:
    """Grassmann–Taksar–Heyman state reduction; no subtractions, so small d(s) keep full relative
    precision. ``P[..., S, S]`` (one recurrent class, transient states allowed) -> ``d[..., S]``.
    Not differentiable. Elimination :func:`_eliminate`, back substitution :func:`_gth_back`, on
    a batch-innermost copy (see :func:`_batch_last`), in the same arithmetic as the textbook loop.
    """
    A, batch = _batch_last(P)
    exit_mass = _eliminate(A)
    return _gth_back(A, exit_mass, math.prod(batch)).reshape(*batch, P.shape[-1])


def _reduction_solve(P: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``(I - P) x = b`` with ``x[..., 0, :] = 0`` by GTH state reduction, for a stochastic
    irreducible ``P[..., S, S]`` and a consistent ``b[..., S, k]`` (``dᵀb = 0``). Not
    differentiable.

    Each equation is used in the form ``Σ_{j≠i} P_ij (x_i - x_j) = b_i``, which needs only the
    off-diagonal entries (``1 - P_ii`` is never formed). Eliminating the last state gives the same
    form on the remaining states, with GTH's weights ``P_ij + P_in P_nj / s_n`` and
    ``b_i + P_in b_n / s_n`` (``s_n = Σ_{j<n} P_nj``), so a nearly decomposable chain (e.g.
    self-loops of probability 1 - 1e-22, where ``I - P + 1dᵀ`` is singular in float64) is solved
    as accurately as a well-mixing one. The matrix is eliminated once per chain
    (:func:`_eliminate`, batch innermost) and the right-hand sides go through the two triangular
    factors of that elimination (:class:`_Factors`), broadcast over the batch dims of ``b``.
    """
    _, factors = _factorize(P.detach())
    return factors.solve(b.detach())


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
