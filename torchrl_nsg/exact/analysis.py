"""Exact policy-gradient quantities of finite ergodic MDPs (thesis ch. 2, 4.1, 5.2).

Shapes (``...`` are broadcast batch dims: MDPs, seeds, hyper-parameters):

* ``P[..., S, A, S]``  transition probabilities p(s'|s, a)
* ``R[..., S, A, S]``  rewards r(s, a, s')
* ``pi[..., S, A]``    policy π(a|s)
* ``score[..., S, A, n]``  ψ(s, a) = ∇θ ln π(a|s)

Everything is pure torch and differentiable; use float64 (the solves near saturated policies need
it).  Natural-gradient solves are done as weighted least-squares problems (Theorem 3 and the
compatible-function form of Kakade's NPG) on the weighted design matrix X (metric F = XᵀX), whose
condition number is the square root of the metric's; see :func:`weighted_least_squares`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict

from torchrl_nsg._validation import checked
from torchrl_nsg.exact import _checks
from torchrl_nsg.exact.markov import fundamental_solve, stationary_distribution

__all__ = [
    "DEFAULT_RCOND",
    "analyze",
    "average_reward",
    "differential_action_values",
    "discounted",
    "expected_reward",
    "hessian",
    "log_stationary_derivative",
    "lsd_projection",
    "lsd_relative_error_d",
    "min_norm_lstsq",
    "policy_chain",
    "pseudo_newton_direction",
    "pseudo_newton_solve",
    "sigmoid_logit_hessian",
    "sigmoid_logit_terms",
    "solve_metric",
    "weighted_least_squares",
]

#: Relative singular-value cutoff of the weighted design matrix X (metric F = XᵀX), i.e. 1e-24 on
#: the metric's eigenvalues; applied to the column-scaled X to decide full rank, and to X itself
#: for the pseudo-inverse. Exactly redundant directions of X have σ ≈ 1e-16·σ_max (rounding), so
#: 1e-12 removes them with four orders of margin while keeping every genuine direction of metrics
#: with condition numbers up to ~1e22 after column scaling (in logit coordinates the scaled X of
#: saturated policies, |θᵀφ| ≤ 50, stays below ~1e3).
DEFAULT_RCOND = 1e-12


def _expand_inputs(P: torch.Tensor, R: torch.Tensor, pi: torch.Tensor, score: torch.Tensor):
    """Broadcast the batch dims of ``P, R [..., S, A, S]``, ``pi [..., S, A]`` and
    ``score [..., S, A, n]``; returns ``(batch, P, R, pi, score)`` expanded to ``batch``."""
    batch = torch.broadcast_shapes(P.shape[:-3], R.shape[:-3], pi.shape[:-2], score.shape[:-3])
    S, A, n = score.shape[-3], score.shape[-2], score.shape[-1]
    return (
        batch,
        P.expand(*batch, S, A, S),
        R.expand(*batch, S, A, S),
        pi.expand(*batch, S, A),
        score.expand(*batch, S, A, n),
    )


@checked(_checks.check_policy_chain_args)
def policy_chain(P: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
    """State chain of a policy: ``P_pi[..., s, s'] = Σ_a π(a|s) p(s'|s, a)``."""
    # Σ_a π(a|s) p(·|s, a) accumulated action by action, in the order (and with the bits) of
    # ``(pi.unsqueeze(-1) * P).sum(-2)``: no [..., S, A, S] temporary and no strided reduction
    # over the short action axis (einsum would route it through a batched matmul with inner
    # dimension |A|); several times faster on population batches
    out = pi[..., 0, None] * P[..., 0, :]
    for a in range(1, P.shape[-2]):
        out = out + pi[..., a, None] * P[..., a, :]
    return out


@checked(_checks.check_expected_reward_args)
def expected_reward(P: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``r̄(s, a) = Σ_s' p(s'|s, a) r(s, a, s')`` -> ``[..., S, A]`` (does not depend on θ)."""
    return (P * R).sum(-1)


@checked(_checks.check_average_reward_args)
def average_reward(P: torch.Tensor, R: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
    """Average reward ``R(θ) = Σ d(s) π(a|s) r̄(s, a)`` (eq 2.6) -> ``[...]``; differentiable."""
    d = stationary_distribution(policy_chain(P, pi))
    return torch.einsum("...s,...sa,...sa->...", d, pi, expected_reward(P, R))


@checked(_checks.check_lsd_args)
def log_stationary_derivative(
    P: torch.Tensor, pi: torch.Tensor, score: torch.Tensor, d: torch.Tensor | None = None
) -> torch.Tensor:
    """LSD ``∇θ ln d(s)`` -> ``[..., S, n]`` from the backward chain (ch. 4.2, Proposition 5).

    Differentiating the balance equation (eq 2.2) and dividing by d(s') gives the backward-chain
    fixed point ``L(s') = Σ_s q(s|s') L(s) + g(s')`` with ``q(s|s') = d(s) p_π(s'|s) / d(s')`` and
    ``g(s') = Σ_{s,a} d(s) π(a|s) p(s'|s,a) ψ(s,a) / d(s')``, plus the constraint ``Σ d L = 0``.
    It is solved as ``(I - Q + 1 dᵀ) L = g`` (d is stationary for Q and dᵀg = 0). Working with the
    ratios avoids dividing an absolutely-accurate ∇d by a tiny d.
    """
    P_pi = policy_chain(P, pi)
    if d is None:
        d = stationary_distribution(P_pi)
    dc = d.clamp_min(torch.finfo(d.dtype).tiny)
    Q_back = (dc.unsqueeze(-1) * P_pi).transpose(-1, -2) / dc.unsqueeze(-1)  # [..., s', s]
    # g(s') d(s') = Σ_{s,a} p(s'|s,a) [d(s) π(a|s) ψ(s,a)]: one batched matmul over (s, a)
    weighted = (dc.unsqueeze(-1) * pi).unsqueeze(-1) * score  # [..., S, A, n]
    batch = torch.broadcast_shapes(P.shape[:-3], weighted.shape[:-3])
    S, A = P.shape[-3], P.shape[-2]
    Pf = P.expand(*batch, S, A, S).reshape(*batch, S * A, S)
    Wf = weighted.expand(*batch, *weighted.shape[-3:]).reshape(*batch, S * A, -1)
    g = (Pf.transpose(-1, -2) @ Wf) / dc.unsqueeze(-1)
    return fundamental_solve(Q_back, d, g)


@checked(_checks.check_differential_values_args)
def differential_action_values(
    P: torch.Tensor, R: torch.Tensor, pi: torch.Tensor, d: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Average-reward (differential) values: ``(rho[...], h[..., S], Q[..., S, A])`` with
    ``h = (I - P_π + 1dᵀ)⁻¹(r_π - ρ1)`` (so dᵀh = 0) and ``Q = r̄ - ρ + P h``."""
    P_pi = policy_chain(P, pi)
    if d is None:
        d = stationary_distribution(P_pi)
    rbar = expected_reward(P, R)
    r_pi = (pi * rbar).sum(-1)
    rho = (d * r_pi).sum(-1)
    h = fundamental_solve(P_pi, d, (r_pi - rho.unsqueeze(-1)).unsqueeze(-1)).squeeze(-1)
    Q = rbar - rho[..., None, None] + torch.einsum("...sat,...t->...sa", P, h)
    return rho, h, Q


@checked(_checks.check_weighted_least_squares_args)
def weighted_least_squares(
    weights: torch.Tensor,
    basis: torch.Tensor,
    target: torch.Tensor,
    rcond: float = DEFAULT_RCOND,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-norm solution of ``min_w Σ_i weights_i (target_i - basis_iᵀ w)²``.

    The columns of ``X = sqrt(weights)·basis`` are first scaled to unit norm. Where the scaled X
    has full column rank (by the cutoff below) the least-squares solution is unique and is taken
    from the scaled problem, refined by one step of the corrected semi-normal equations (see
    :func:`_seminormal_refinement`): ill-conditioning that is only a column scaling — the metric
    in logit coordinates near a saturated policy, where d(s)π(a|s) spans tens of orders of
    magnitude — then costs no accuracy. Elsewhere (redundant features, F_s with n ≥ |S|) the
    minimum-norm (pseudo-inverse) solution of the unscaled X is returned.

    Args:
        weights: ``[..., m]`` non-negative sample weights (here d(s)π(a|s), flattened over (s, a)).
        basis: ``[..., m, n]``.
        target: ``[..., m]``.
        rcond: relative rank cutoff: directions with singular values below about ``rcond·σ_max``
            (of the column-scaled X for the full-rank test, of X for the pseudo-inverse) are
            treated as zero. See :data:`DEFAULT_RCOND`. On CPU a Householder QR with a rank
            test is used (see :func:`_qr_lstsq`; deterministic), on other devices an SVD.

    Returns:
        ``(w[..., n], rank[...])``. ``w`` solves the normal equations ``(XᵀX) w = Xᵀy`` — the
        natural-gradient equation ``F w = ∇R`` — with a residual at rounding level in the kept
        directions, because the factorization works on X (condition √cond(F)) rather than on F.
    """
    sw = weights.clamp_min(0).sqrt()
    X = sw.unsqueeze(-1) * basis
    y = sw * target
    m, n = X.shape[-2], X.shape[-1]
    col = X.norm(dim=-2)  # [..., n]
    col = torch.where(col > 0, col, torch.ones_like(col))
    Xs = X / col.unsqueeze(-2)
    z, rank = min_norm_lstsq(Xs, y, rcond)
    full = rank == n
    if m >= n and bool(full.any()):
        z = _seminormal_refinement(Xs, y, z, full)
    if bool(full.all()):
        return z / col, rank
    w0, rank0 = min_norm_lstsq(X, y, rcond)
    return torch.where(full.unsqueeze(-1), z / col, w0), torch.where(full, rank, rank0)


def _seminormal_refinement(
    Xs: torch.Tensor, y: torch.Tensor, z: torch.Tensor, full: torch.Tensor
) -> torch.Tensor:
    """One step of the corrected semi-normal equations: ``z + R⁻¹R⁻ᵀ(Xsᵀy - XsᵀXs z)`` with
    ``Xs = QR``, kept where ``full`` and where it lowers the normal-equation residual.

    The orthogonal factorization has a normwise backward error, which moves components of z that
    are small because their columns only meet rows of tiny weight (rare states of a saturated
    policy, logit coordinates) by ~ε‖y‖. ``Xsᵀy`` and ``XsᵀXs``, formed directly, are accurate
    relative to the rows each component touches; the correction restores those components (to
    ~1e-14 on logit-coordinate NSG with d(s) down to 1e-25, where the QR alone is off by 1e-5).
    """
    R = torch.linalg.qr(Xs, mode="reduced").R  # (reduced: differentiable)
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    R = torch.where(full[..., None, None], R, eye)  # no division by a rank-deficient R
    XsT = Xs.transpose(-1, -2)
    b = (XsT @ y.unsqueeze(-1)).squeeze(-1)
    G = XsT @ Xs

    def residual(v: torch.Tensor) -> torch.Tensor:
        return b - (G @ v.unsqueeze(-1)).squeeze(-1)

    r0 = residual(z)
    t = torch.linalg.solve_triangular(R.transpose(-1, -2), r0.unsqueeze(-1), upper=False)
    z1 = z + torch.linalg.solve_triangular(R, t, upper=True).squeeze(-1)
    better = full & (residual(z1).norm(dim=-1) < r0.norm(dim=-1))
    return torch.where(better.unsqueeze(-1), z1, z)


def min_norm_lstsq(
    X: torch.Tensor, y: torch.Tensor, rcond: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-norm ``argmin ‖X w - y‖`` with relative rank cutoff ``rcond`` -> ``(w, rank)``.

    ``X [..., m, n]``, ``y [..., m]`` -> ``w [..., n]``, ``rank [...]``. The least-squares solve
    of :func:`weighted_least_squares` (the Theorem 3 / Kakade regressions), without input checks.
    Same inputs give the same bits: on CPU a Householder QR (:func:`_qr_lstsq`; LAPACK's
    ``gelsy``, the column-pivoted QR used before, differs by ~1e-12 between identical calls under
    MKL), elsewhere, when ``X`` is wide or when a derivative is needed an SVD
    (:func:`_svd_lstsq`).

    Examples:
        >>> import torch
        >>> X = torch.tensor([[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
        >>> w, rank = min_norm_lstsq(X, torch.tensor([2.0, 2.0, 0.0], dtype=torch.float64), 1e-12)
        >>> w.round(decimals=12).tolist(), int(rank)  # rank 1: the minimum-norm solution
        ([1.0, 1.0], 1)
    """
    m, n = X.shape[-2], X.shape[-1]
    needs_grad = torch.is_grad_enabled() and (X.requires_grad or y.requires_grad)
    if X.device.type == "cpu" and m >= n >= 1 and not needs_grad:
        return _qr_lstsq(X, y, rcond)
    return _svd_lstsq(X, y, rcond)


def _svd_lstsq(X: torch.Tensor, y: torch.Tensor, rcond: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-inverse solve by SVD: singular values ``<= rcond·σ_max`` are dropped."""
    U, s, Vh = torch.linalg.svd(X, full_matrices=False)
    keep = s > rcond * s[..., :1]
    inv = torch.where(keep, 1.0 / torch.where(keep, s, torch.ones_like(s)), torch.zeros_like(s))
    coef = torch.einsum("...mk,...m->...k", U, y) * inv
    w = torch.einsum("...kn,...k->...n", Vh, coef)
    return w, keep.sum(-1)


#: Power iterations of the rank test of :func:`_qr_lstsq` (each: two triangular solves).
_RANK_TEST_ITERATIONS = 3


def _full_rank(R: torch.Tensor, rcond: float) -> torch.Tensor:
    """Whether the upper-triangular ``R[..., n, n]`` (of X = QR) has ``σ_min > rcond·σ_max``.

    σ_min is estimated by inverse power iteration on RᵀR, σ_max by the largest column norm of R
    (``σ_max ∈ [that, √n·that]``), from a fixed pseudo-random start vector (deterministic; a
    structured one such as all-ones is orthogonal to the null vector of two equal columns). The
    estimate of σ_min is an upper bound that converges fast where it matters: a redundant
    direction has σ ≈ 1e-16·σ_max (rounding), four orders below the cutoff 1e-12
    (:data:`DEFAULT_RCOND`), so each iteration amplifies its component by ≥ 1e8 and three
    iterations find it from any start vector not orthogonal to it within 1e-12. Genuine
    directions near the cutoff are classified to within a factor of about √n, as by the
    condition estimate of LAPACK's ``gelsy``. An exactly singular R gives NaN: not full rank.
    """
    n = R.shape[-1]
    gen = torch.Generator().manual_seed(0)
    v = torch.randn(n, 1, generator=gen, dtype=R.dtype).to(R.device)
    v = (v / v.norm()).expand(*R.shape[:-1], 1)
    Rt = R.transpose(-1, -2)
    growth = torch.ones(R.shape[:-2], dtype=R.dtype, device=R.device)
    for _ in range(_RANK_TEST_ITERATIONS):
        t = torch.linalg.solve_triangular(Rt, v, upper=False)
        x = torch.linalg.solve_triangular(R, t, upper=True)  # (RᵀR)⁻¹ v
        growth = x.norm(dim=(-2, -1))  # ≤ 1/σ_min², → 1/σ_min²
        v = x / growth[..., None, None]
    sigma_min = growth.rsqrt()
    sigma_max = R.norm(dim=-2).amax(-1)
    return sigma_min > rcond * sigma_max


def _qr_lstsq(X: torch.Tensor, y: torch.Tensor, rcond: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Least squares for ``X[..., m, n]`` with m ≥ n by Householder QR (``geqrf``, no pivoting):
    ``w = R⁻¹ (Qᵀy)[:n]`` where X has full column rank by :func:`_full_rank`; the other problems
    (rank-deficient) get the SVD's minimum-norm solution. Bitwise reproducible, and faster than
    ``gelsy`` on population batches (bench/bench_validation.py); backward stable like it, so the
    natural-gradient residuals ‖Fw - ∇R‖/‖∇R‖ stay at rounding level (tests/test_exact.py)."""
    m, n = X.shape[-2], X.shape[-1]
    batch = torch.broadcast_shapes(X.shape[:-2], y.shape[:-1])
    X, y = X.expand(*batch, m, n), y.expand(*batch, m)
    a, tau = torch.geqrf(X)
    R = a[..., :n, :].triu()
    full = _full_rank(R, rcond)
    eye = torch.eye(n, dtype=R.dtype, device=R.device)
    R = torch.where(full[..., None, None], R, eye)  # no division by a singular R
    qty = torch.ormqr(a, tau, y.unsqueeze(-1), left=True, transpose=True)[..., :n, :]
    w = torch.linalg.solve_triangular(R, qty, upper=True).squeeze(-1)
    rank = torch.full(batch, n, dtype=torch.long, device=X.device)
    if bool(full.all()):
        return w, rank
    idx = (~full).reshape(-1).nonzero().squeeze(-1)
    w_d, rank_d = _svd_lstsq(X.reshape(-1, m, n)[idx], y.reshape(-1, m)[idx], rcond)
    w = w.reshape(-1, n).index_copy(0, idx, w_d).reshape(*batch, n)
    rank = rank.reshape(-1).index_copy(0, idx, rank_d).reshape(batch)
    return w, rank


@checked(_checks.check_solve_metric_args)
def solve_metric(G: torch.Tensor, g: torch.Tensor, rcond: float = 1e-12) -> torch.Tensor:
    """Pseudo-inverse solve ``G⁺ g`` for a symmetric positive semi-definite ``G[..., n, n]`` given
    explicitly (e.g. the pseudo-Newton metric -H̃).

    Eigenvalues below ``rcond·λ_max`` are dropped. ``eigh`` resolves eigenvalues to about
    ``n·1e-16·λ_max``, so the default 1e-12 keeps three orders of margin above rounding noise.
    Prefer :func:`weighted_least_squares` when the metric is a weighted Gram matrix XᵀX: it works
    on X and resolves eigenvalues of G down to ~1e-24·λ_max.
    """
    evals, evecs = torch.linalg.eigh(G)
    keep = evals > rcond * evals[..., -1:].clamp_min(torch.finfo(G.dtype).tiny)
    inv = torch.where(keep, 1.0 / torch.where(keep, evals, torch.ones_like(evals)), 0.0)
    return torch.einsum("...ij,...j->...i", evecs, inv * torch.einsum("...ji,...j->...i", evecs, g))


def _flatten_sa(t: torch.Tensor, tail: int) -> torch.Tensor:
    """Merge the (S, A) dims that sit just before the last ``tail`` dims."""
    shape = t.shape
    cut = len(shape) - tail
    return t.reshape(*shape[: cut - 2], shape[cut - 2] * shape[cut - 1], *shape[cut:])


@checked(_checks.check_analyze_args)
def analyze(
    P: torch.Tensor,
    R: torch.Tensor,
    pi: torch.Tensor,
    score: torch.Tensor,
    *,
    rcond: float = DEFAULT_RCOND,
    natural: tuple[str, ...] = ("kakade_npg", "nsg"),
    check: bool = True,
    stationary: torch.Tensor | None = None,
    lsd: bool = True,
) -> TensorDict:
    """All average-reward quantities of a parameterized policy on a finite MDP.

    Returns a TensorDict with batch size the broadcast batch shape ``[...]`` and keys

    * ``stationary`` ``[..., S]`` — d(s) (eq 2.2, GTH),
    * ``average_reward`` ``[...]`` — R(θ) (eq 2.6),
    * ``policy_gradient`` ``[..., n]`` — ∇R (eq 2.8, evaluated as Σ dπ ψ (Q - V)),
    * ``lsd`` ``[..., S, n]`` — ∇θ ln d(s) (ch. 4),
    * ``fisher_state`` ``[..., n, n]`` — F_s (eq 5.5),
    * ``fisher_action`` ``[..., n, n]`` — Kakade's F̄_a (eq 5.7),
    * ``fisher_state_action`` ``[..., n, n]`` — F_sa = F_s + F̄_a (eq 5.4),
    * ``kakade_npg`` ``[..., n]`` — F̄_a⁺∇R, computed as the compatible least-squares fit of the
      differential advantage, ``argmin Σ dπ (Q(s,a) - V(s) - ψᵀw)²``,
    * ``nsg`` ``[..., n]`` — F_sa⁺∇R, computed as Theorem 3's regression
      ``argmin Σ dπ (r̄(s,a) - (ψ + ∇ln d)ᵀω)²`` with the advantage in place of r̄ (same normal
      equations, see the comment in the code),
    * ``kakade_residual``, ``nsg_residual`` ``[...]`` — ``‖F w - ∇R‖ / ‖∇R‖``.

    ``stationary`` ``[..., S]``: d(s) of this very policy when the caller has it already (e.g.
    from a line search at the same θ); it is then used as is (no GTH pass, no check).
    ``lsd=False`` skips ∇ln d (an |S|-column solve per learner) and with it the keys ``lsd``,
    ``fisher_state`` and ``fisher_state_action`` (for callers that need only R, ∇R and Kakade's
    direction; ``"nsg"`` then may not be requested).
    ``check=False`` skips the single-recurrent-class check of :func:`stationary_distribution`
    (for callers that have checked already). ``natural`` selects which natural gradients (and
    residuals) are solved for — each is one least-squares solve per learner, the dominant cost on
    populations; pass ``()`` for none.

    Singular metrics (F_s always when n ≥ |S|; F̄_a and F_sa with redundant features) get the
    minimum-norm least-squares (pseudo-inverse) solution with cutoff ``rcond`` on the singular
    values of the weighted design matrix (see :func:`weighted_least_squares`).

    Near saturated policies pass scores in logit coordinates when the features Φ are square and
    invertible (sigmoid policy: ψ_u(s, a) = (1{a=0} - π(a₀|s)) e_s, with π(a₁|s) rather than
    1 - π(a₀|s) for the first entry) and map back with w_θ = Φ⁻¹ w_u: there the metric's
    ill-conditioning is a column scaling, solved to ~1e-14, while in θ coordinates float64
    cannot represent its small directions (errors of O(1) and more with residuals still ~1e-15).
    """
    unknown = set(natural) - {"kakade_npg", "nsg"}
    if unknown:
        raise ValueError(f"natural: unknown entries {sorted(unknown)}; use 'kakade_npg', 'nsg'")
    if not lsd and "nsg" in natural:
        raise ValueError("natural: 'nsg' needs lsd=True (its basis is ψ + ∇ln d)")
    batch, P, R, pi, score = _expand_inputs(P, R, pi, score)

    if stationary is None:
        d = stationary_distribution(policy_chain(P, pi), check=check)
    else:
        d = stationary.expand(*batch, P.shape[-1])
    rho, _, Q = differential_action_values(P, R, pi, d)
    dpi = d.unsqueeze(-1) * pi  # [..., S, A]
    adv = Q - (pi * Q).sum(-1, keepdim=True)  # differential advantage, Σ_a π A = 0

    # ∇R = Σ dπ ψ A: equal to eq 2.8, Σ dπ (ψ + ∇ln d) r̄, since Σ_a π ψ = 0 and
    # Σ d ∇ln d = 0, but without ∇ln d, whose rows for rare states carry absolute errors that
    # eq 2.8 turns into a relative error of ~1e-4 near saturated policies.
    grad = torch.einsum("...sa,...san,...sa->...n", dpi, score, adv)
    F_a = torch.einsum("...sa,...sam,...san->...mn", dpi, score, score)
    out = TensorDict(
        {"stationary": d, "average_reward": rho, "policy_gradient": grad, "fisher_action": F_a},
        batch_size=batch,
    )
    if lsd:
        L = log_stationary_derivative(P, pi, score, d)
        phi = score + L.unsqueeze(-2)  # ψ + ∇ ln d, eq 5.13
        F_s = torch.einsum("...s,...sm,...sn->...mn", d, L, L)
        out["lsd"] = L
        out["fisher_state"] = F_s
        out["fisher_state_action"] = F_s + F_a
    w_flat = _flatten_sa(dpi, 0)
    gnorm = grad.norm(dim=-1).clamp_min(torch.finfo(grad.dtype).tiny)

    def residual(F: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return (torch.einsum("...mn,...n->...m", F, w) - grad).norm(dim=-1) / gnorm

    adv_flat = _flatten_sa(adv, 0)
    if "kakade_npg" in natural:
        w, _ = weighted_least_squares(w_flat, _flatten_sa(score, 1), adv_flat, rcond)
        out["kakade_npg"] = w
        out["kakade_residual"] = residual(F_a, w)
    if "nsg" in natural:
        # Theorem 3 regresses r̄ on φ = ψ + ∇ln d; regressing A instead gives the same normal
        # equations (Σ dπ φ (r̄ - A) = 0), and errors in ∇ln d then meet Σ_a π A = 0.
        w, _ = weighted_least_squares(w_flat, _flatten_sa(phi, 1), adv_flat, rcond)
        out["nsg"] = w
        out["nsg_residual"] = residual(out["fisher_state_action"], w)
    return out


@checked(_checks.check_discounted_args)
def discounted(
    P: torch.Tensor, R: torch.Tensor, pi: torch.Tensor, score: torch.Tensor, gamma: float
) -> TensorDict:
    """Discounted quantities (eq 2.9–2.11) for ``γ ∈ [0, 1)``.

    ``V_γ(s) = E[Σ_{k≥1} γ^{k-1} r_{t+k} | s_t = s]`` (the reward r_{t+1} is earned from s_t), so
    ``V = (I - γP_π)⁻¹ r_π`` and ``Q_γ(s,a) = r̄(s,a) + γ Σ_s' p(s'|s,a) V(s')``.

    Keys: ``value`` ``[..., S]``, ``action_value`` ``[..., S, A]``, ``biased_gradient`` ``[..., n]``
    (eq 2.10, the first term of eq 2.9), ``lsd_term`` ``[..., n]`` (the second term of eq 2.9,
    ``(1-γ) Σ d ∇ln d V``; ``biased_gradient + lsd_term = ∇R``) and ``epsilon`` ``[...]`` (Lemma 1,
    eq 2.11; for ε ≤ 1 the angle to ∇R is at most ``acos((1-ε)/(1+ε))`` — the thesis's proof,
    appendix 1.2, needs ε ≤ 1 — and ε = O(1-γ) as γ → 1).
    """
    from torchrl_nsg._validation import check_in_range

    gamma = check_in_range("gamma", gamma, 0.0, 1.0, high_inclusive=False)
    batch, P, R, pi, score = _expand_inputs(P, R, pi, score)

    P_pi = policy_chain(P, pi)
    d = stationary_distribution(P_pi)
    L = log_stationary_derivative(P, pi, score, d)
    rbar = expected_reward(P, R)
    r_pi = (pi * rbar).sum(-1)
    eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
    V = torch.linalg.solve(eye - gamma * P_pi, r_pi.unsqueeze(-1)).squeeze(-1)
    Qg = rbar + gamma * torch.einsum("...sat,...t->...sa", P, V)
    biased = torch.einsum("...s,...sa,...san,...sa->...n", d, pi, score, Qg)
    lsd_term = (1.0 - gamma) * torch.einsum("...s,...sn,...s->...n", d, L, V)
    eps = lsd_term.norm(dim=-1) / biased.norm(dim=-1).clamp_min(torch.finfo(P.dtype).tiny)
    return TensorDict(
        {
            "value": V,
            "action_value": Qg,
            "biased_gradient": biased,
            "lsd_term": lsd_term,
            "epsilon": eps,
        },
        batch_size=batch,
    )


@checked(_checks.check_hessian_args)
def hessian(
    P: torch.Tensor,
    R: torch.Tensor,
    policy: Callable[[torch.Tensor], torch.Tensor],
    theta: torch.Tensor,
) -> torch.Tensor:
    """Hessian ``∇²θ R(θ)`` (eq 5.10) -> ``[..., n, n]`` by double back-propagation.

    Args:
        policy: maps ``theta[..., n]`` to ``pi[..., S, A]``; learners in the leading dims must be
            independent (the Hessian of the summed rewards is then block diagonal and each block is
            read off with one backward pass per parameter: n passes in all, batched over ``...``).
        theta: ``[..., n]``.
    """
    theta = theta.detach().requires_grad_(True)
    with torch.enable_grad():
        Rval = average_reward(P, R, policy(theta))
        (g,) = torch.autograd.grad(Rval.sum(), theta, create_graph=True)
        rows = []
        for k in range(theta.shape[-1]):
            (row,) = torch.autograd.grad(g[..., k].sum(), theta, retain_graph=True)
            rows.append(row)
    return torch.stack(rows, dim=-2).detach()


@checked(_checks.check_sigmoid_hessian_args)
def sigmoid_logit_hessian(
    P: torch.Tensor, R: torch.Tensor, pi: torch.Tensor, d: torch.Tensor | None = None
) -> torch.Tensor:
    """Analytic Hessian ``∂²R/∂u∂u`` -> ``[..., S, S]`` of a two-action policy in its logit
    coordinates ``u_s = ln π(a₀|s)/π(a₁|s)`` (the sigmoid policy: u = Φθ, so that the Hessian in
    θ is ``Φᵀ H_u Φ``), from two solves with the fundamental matrix instead of n backward passes.

    With ``c_s = π(a₀|s)π(a₁|s)`` (= ∂π(a₀|s)/∂u_s), ``Δ_s = Q(s, a₀) - Q(s, a₁)`` (differential
    action values), ``D(s, s') = p(s'|s, a₀) - p(s'|s, a₁)`` and ``L = ∂ln d/∂u`` (ch. 4's LSD in
    u coordinates, ψ_u(s, a) = (1{a=a₀} - π(a₀|s)) e_s), the gradient is
    ``∂R/∂u_s = d(s) c_s Δ_s`` (eq 2.8 in these coordinates) and

    ``∂²R/∂u_s∂u_t = d(s) L(s, t) c_s Δ_s + δ_st d(s) c_s (π(a₁|s) - π(a₀|s)) Δ_s
    + d(s) c_s Σ_s' D(s, s') X(s', t)``,

    where ``X[:, t] = ∂h/∂u_t`` (up to a constant, which D annihilates: its rows sum to 0) solves
    ``(I - P_π) X[:, t] = e_t c_t Δ_t - 1 ∂R/∂u_t`` — the derivative of the Poisson equation
    ``(I - P_π) h = r_π - ρ1``. The result is symmetrized (it is symmetric up to rounding).

    Args:
        P, R: ``[..., S, 2, S]``; pi: ``[..., S, 2]``; d: the stationary distribution if known.
    """
    if pi.shape[-1] != 2:
        raise ValueError(f"pi: expected two actions [..., S, 2], got {tuple(pi.shape)}")
    S = P.shape[-1]
    eye = torch.eye(S, dtype=pi.dtype, device=pi.device)
    coef = torch.stack([pi[..., 1], -pi[..., 0]], -1)  # 1{a=a0} - π(a0|s), no cancellation
    score_u = coef.unsqueeze(-1) * eye.unsqueeze(-2)  # [..., S, 2, S]
    batch, P, R, pi, score_u = _expand_inputs(P, R, pi, score_u)
    P_pi = policy_chain(P, pi)
    if d is None:
        d = stationary_distribution(P_pi, check=False)
    d = d.expand(*batch, S)
    L = log_stationary_derivative(P, pi, score_u, d)  # [..., S, S]
    _, _, Q = differential_action_values(P, R, pi, d)
    c = pi[..., 0] * pi[..., 1]
    delta = Q[..., 0] - Q[..., 1]
    grad_u = d * c * delta  # [..., S]
    rhs = torch.diag_embed(c * delta) - grad_u.unsqueeze(-2)  # column t: e_t c_t Δ_t - 1 g_t
    X = fundamental_solve(P_pi, d, rhs)
    D = P[..., 0, :] - P[..., 1, :]  # [..., S, S]
    dc = (d * c).unsqueeze(-1)
    H = dc * (L * delta.unsqueeze(-1) + D @ X)
    H = H + torch.diag_embed(d * c * (pi[..., 1] - pi[..., 0]) * delta)
    return 0.5 * (H + H.transpose(-1, -2))


@checked(_checks.check_pseudo_newton_args)
def pseudo_newton_direction(
    H: torch.Tensor, grad: torch.Tensor, rel_floor: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-Newton ascent direction ``(-H̃)⁻¹ ∇R`` of thesis ch. 5.5.1 (iv).

    The thesis does not say how the Hessian is made definite. We take the spectral absolute value:
    with ``-H = V Λ Vᵀ``, ``-H̃ = V max(|Λ|, rel_floor·max|Λ|) Vᵀ``. Far from the optimum H is
    often indefinite (ch. 5.2.3); flipping the sign of its positive-curvature eigenvalues (instead
    of clipping them to a floor) keeps the step an ascent direction that also moves away from
    saddles along those directions, with the Newton step length where the curvature is large, and
    equals the Newton step wherever H is negative definite. The floor bounds the step along
    (nearly) flat directions.

    Args:
        H: ``[..., n, n]`` Hessian ∇²R (symmetric).
        grad: ``[..., n]`` ∇R.
        rel_floor: relative eigenvalue floor (> 0).

    Returns:
        ``(w[..., n], G[..., n, n])`` with ``G = -H̃`` positive definite and ``G w = ∇R``.
    """
    from torchrl_nsg._validation import check_positive

    check_positive("rel_floor", rel_floor)
    w, evecs, mag = pseudo_newton_solve(H, grad, rel_floor)
    G = torch.einsum("...ij,...j,...kj->...ik", evecs, mag, evecs)
    return w, G


def pseudo_newton_solve(
    H: torch.Tensor, grad: torch.Tensor, rel_floor: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The arithmetic of :func:`pseudo_newton_direction` without forming ``-H̃`` (the learners
    need only w; no input checks): ``H [..., n, n]``, ``grad [..., n]`` ->
    ``(w[..., n], V[..., n, n], max(|Λ|, floor)[..., n])`` with −H = VΛVᵀ, the floor
    ``rel_floor·max|Λ|`` and w = V diag(1/max(|Λ|, floor)) Vᵀ ∇R.

    Examples:
        >>> import torch
        >>> H = torch.tensor([[-2.0, 0.0], [0.0, 4.0]], dtype=torch.float64)
        >>> w, V, mag = pseudo_newton_solve(H, torch.tensor([2.0, 4.0], dtype=torch.float64), 1e-3)
        >>> w.tolist(), mag.tolist()  # |eigenvalues| of -H: an ascent direction
        ([1.0, 1.0], [4.0, 2.0])
    """
    evals, evecs = torch.linalg.eigh(torch.add(H, H.transpose(-1, -2)).mul_(-0.5))
    mag = evals.abs()
    mag = torch.maximum(mag, rel_floor * mag.amax(-1, keepdim=True).clamp_min(1e-300))
    w = torch.einsum("...ij,...j->...i", evecs, torch.einsum("...ji,...j->...i", evecs, grad) / mag)
    return w, evecs, mag


def sigmoid_logit_terms(
    P: torch.Tensor,
    rbar: torch.Tensor,
    pi: torch.Tensor,
    *,
    stationary: torch.Tensor | None = None,
    natural: tuple[str, ...] = (),
    hessian: bool = False,
    free: torch.Tensor | None = None,
    rcond: float = DEFAULT_RCOND,
    action_difference: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The exact quantities of a two-action policy in its logit coordinates
    ``u_s = ln π(a₀|s)/π(a₁|s)``, for the exact-metric learners (no input checks, not
    differentiable: the learners check their tables once).

    Same quantities as :func:`analyze` with the logit-coordinate scores
    ``ψ_u(s, a) = (1{a=a₀} - π(a₀|s)) e_s`` and as :func:`sigmoid_logit_hessian`, from the closed
    forms this score allows, with one GTH elimination of ``P_π`` serving d, h, the LSD and the
    Hessian's solve (:func:`torchrl_nsg.exact.markov._factorize`). With ``c_s = π(a₀|s)π(a₁|s)`` and
    ``Δ_s = Q(s, a₀) - Q(s, a₁)``:

    * ``grad`` ``[..., S]`` — ∂R/∂u_s = d(s) c_s Δ_s (eq 2.8),
    * ``kakade_npg`` ``[..., S]`` — F̄_a = diag(d c) in these coordinates, so the compatible fit
      is w_s = Δ_s where d(s)c_s > 0 and 0 elsewhere (the minimum-norm solution),
    * ``nsg`` ``[..., S]`` — rotating each state's two rows of Theorem 3's weighted regression by
      the orthogonal ``[[√π₀, √π₁], [-√π₁, √π₀]]`` turns it, exactly, into
      ``min_w Σ_s d(s) (L_s·w)² + Σ_s d(s) c_s (w_s - Δ_s)²`` (``L = ∂ln d/∂u``; the first target
      is Σ_a π A = 0): the least-squares problem ``[√d L; diag(√(dc))] w ≈ [0; √(dc) Δ]``, solved
      with its columns scaled to unit norm by the R factor of one QR and the corrected
      semi-normal equations (one refinement step) — no cancellation between the two actions'
      rows, and the same normal equations ``F_sa w = ∇R`` as :func:`analyze`'s. Learners whose
      scaled design is rank deficient by ``rcond`` (on the R factor's diagonal) are solved by
      :func:`weighted_least_squares` instead (minimum norm),
    * ``lsd`` ``[..., S, S]`` (when ``"nsg"`` or ``hessian``) — the backward-chain fixed point of
      :func:`log_stationary_derivative` with ``g(s', t) = d(t) c_t D(t, s') / d(s')``,
      ``D(s, s') = p(s'|s, a₀) - p(s'|s, a₁)``, solved with the factors of ``P_π``'s elimination
      (the backward chain is its time reversal), so that one elimination serves every solve,
    * ``hessian`` ``[..., S, S]`` (when ``hessian``) — ∂²R/∂u∂u, the formula of
      :func:`sigmoid_logit_hessian`,

    and ``stationary`` ``[..., S]``, ``average_reward`` ``[...]``, ``delta`` ``[..., S]``.

    Args:
        P: ``[..., S, 2, S]``; rbar: ``[..., S, 2]`` (:func:`expected_reward`);
            pi: ``[..., S, 2]``, everywhere > 0 with one recurrent class.
        stationary: d of this policy when known (no GTH back substitution).
        natural: any of ``"kakade_npg"``, ``"nsg"``.
        free: ``[..., S]`` bool, the coordinates whose logit is not clipped; a clipped logit has
            zero derivative (c_s := 0), so its gradient, metric rows/columns and direction
            entries are 0. ``None``: all free.
        action_difference: ``D = P[..., 0, :] - P[..., 1, :]`` ``[..., S, S]`` when the caller
            keeps it (it depends only on the MDP).

    Examples:
        >>> import torch
        >>> from torchrl_nsg.envs import kakade_two_state
        >>> m = kakade_two_state()
        >>> pi = torch.stack([torch.sigmoid(m.theta0), torch.sigmoid(-m.theta0)], -1)
        >>> out = sigmoid_logit_terms(m.P, expected_reward(m.P, m.R), pi, natural=("nsg",))
        >>> out["stationary"].round(decimals=2).tolist(), out["nsg"].shape
        ([0.82, 0.18], torch.Size([2]))
    """
    from torchrl_nsg.exact.markov import _factorize, _fundamental_factored

    S = P.shape[-1]
    P_pi = policy_chain(P, pi, validate=False)  # a private path: inputs checked upstream
    d, fac = _factorize(P_pi, stationary=stationary is None)
    if stationary is not None:
        d = stationary
    batch = torch.broadcast_shapes(P_pi.shape[:-2], d.shape[:-1])
    del P_pi  # the factors hold their own copy; freed here, not at return (fewer fresh pages)
    d = d.expand(*batch, S)
    r_pi = (pi * rbar).sum(-1)
    rho = (d * r_pi).sum(-1)
    h = _fundamental_factored(fac, d, (r_pi - rho.unsqueeze(-1)).unsqueeze(-1))  # [..., S, 1]
    Ph = (P.reshape(*P.shape[:-3], 2 * S, S) @ h).reshape(*batch, S, 2)
    delta = rbar[..., 0] - rbar[..., 1] + Ph[..., 0] - Ph[..., 1]  # Q(s, a0) - Q(s, a1)
    c = pi[..., 0] * pi[..., 1]
    if free is not None:
        c = torch.where(free, c, torch.zeros_like(c))
    dc = d * c
    grad = dc * delta
    out = {"stationary": d, "average_reward": rho, "delta": delta, "grad": grad}
    if "kakade_npg" in natural:
        out["kakade_npg"] = torch.where(dc > 0, delta, torch.zeros_like(delta))
    D = P[..., 0, :] - P[..., 1, :] if action_difference is None else action_difference
    if "nsg" in natural or hessian:
        # the backward chain Q(s|s') = d(s) p_π(s'|s) / d(s') is the time reversal of P_π: its
        # solves reuse P_π's elimination (markov._Factors.solve_reversed_fundamental), no second one
        dcl = d.clamp_min(torch.finfo(d.dtype).tiny)
        # d(s') g(s', t) = d(t) c_t D(t, s'), the right-hand side the reversed solve works on
        # (column-major view of a contiguous product: what LAPACK reads without a copy)
        gd = (dc.unsqueeze(-1) * D).transpose(-1, -2)  # [..., s', t]
        if S > 1:  # h is solved: every later solve has |S| columns and reads the factor matrix
            fac.drop_elimination()
        L = fac.solve_reversed_fundamental(dcl, gd, overwrite=True)
        del gd
        if not hessian:
            del fac  # the factors are not read again: released before the NSG solve's buffers
        out["lsd"] = L
    if "nsg" in natural:
        out["nsg"] = _nsg_logit(d, dc, L, delta, rcond)
    if hessian:
        # column t: e_t c_t Δ_t - 1 g_t, the subtractions of ``diag_embed(c Δ) - 1 gᵀ`` (0 - g
        # off the diagonal, c Δ - g on it) without the diagonal matrix
        rhs = torch.zeros(*batch, S, S, dtype=grad.dtype, device=grad.device)
        rhs.sub_(grad.unsqueeze(-2))
        rhs.diagonal(dim1=-2, dim2=-1).copy_(c * delta - grad)
        X = _fundamental_factored(fac, d, rhs)
        # dc (L Δ + D X) + diag(dc (π₁ - π₀) Δ), symmetrized, in place: the same operations on
        # the same operands, in L's (column-major) layout, which the products with Φ read
        H = L * delta.unsqueeze(-1)
        H += D @ X
        H *= dc.unsqueeze(-1)
        H.diagonal(dim1=-2, dim2=-1).add_(dc * (pi[..., 1] - pi[..., 0]) * delta)
        out["hessian"] = torch.add(H, H.transpose(-1, -2)).mul_(0.5)
    return out


def _nsg_logit(
    d: torch.Tensor, dc: torch.Tensor, L: torch.Tensor, delta: torch.Tensor, rcond: float
) -> torch.Tensor:
    """``argmin_w Σ_s d(s)(L_s·w)² + Σ_s d(s)c_s(w_s - Δ_s)²`` (minimum norm) -> ``[..., S]``;
    see :func:`sigmoid_logit_terms`. ``d, dc, delta [..., S]``, ``L [..., S, S]``. A coordinate
    with d(s)c_s = 0 and a zero LSD column (a clipped logit) gets the row ``e_s`` with target 0 in
    place of its empty column, i.e. w_s = 0, without changing the other coordinates.

    The design ``X = [√d L; diag(√(dc))]`` ``[..., 2S, S]`` is assembled once, column-scaled, in
    the column-major layout LAPACK's ``geqrf`` works in; the products of the corrected
    semi-normal equations use its structure (the lower block is diagonal, the target's upper
    block is zero) instead of products with the whole ``2S × S`` matrix."""
    S = d.shape[-1]
    sq = dc.sqrt()
    empty = dc == 0
    if bool(empty.any()):
        empty = empty & (L == 0).all(-2)
        sq = torch.where(empty, torch.ones_like(sq), sq)
    target = torch.where(empty, torch.zeros_like(sq), sq * delta)
    # [√d L; √(dc)ᵀ] [..., S + 1, S] written in one buffer (no concatenation copy); its column
    # norms are those of X, as ``X.norm(dim=-2)`` (the same bits: X's zeros add nothing)
    stacked = torch.empty(*L.shape[:-2], S + 1, S, dtype=L.dtype, device=L.device)
    top = stacked[..., :S, :]
    torch.mul(d.sqrt().unsqueeze(-1), L, out=top)  # [..., S, S]
    stacked[..., S, :] = sq
    col = stacked.norm(dim=-2)
    col = torch.where(col > 0, col, torch.ones_like(col))
    batch, dtype, device = L.shape[:-2], L.dtype, L.device
    # the scaled upper block √d L / col, column-major (the layout of the QR buffer below and of
    # the products of the refinement); the stacked buffer is released once it is read
    Xt = torch.empty(*batch, S, S, dtype=dtype, device=device).mT
    torch.div(top, col.unsqueeze(-2), out=Xt)
    del stacked, top
    bottom = sq / col  # the scaled lower block's diagonal
    # Xs = X / col, column-major (what LAPACK reads without a reordering copy), factored in
    # place: geqrf on its own output buffer (no copy of the whole design)
    Xs = torch.empty(*batch, S, 2 * S, dtype=dtype, device=device).mT
    Xs[..., :S, :].copy_(Xt)
    Xb = Xs[..., S:, :]
    Xb.zero_()
    Xb.diagonal(dim1=-2, dim2=-1).copy_(bottom)
    tau = torch.empty(*batch, S, dtype=dtype, device=device)
    a = torch.geqrf(Xs, out=(Xs, tau))[0]
    # R (upper triangle of a, the Householder vectors below it are never read by the triangular
    # solves), in a column-major matrix of its own
    R = torch.empty(*batch, S, S, dtype=dtype, device=device).mT
    R.copy_(a[..., :S, :])
    del a, Xs, Xb, tau
    diag = R.diagonal(dim1=-2, dim2=-1).abs()
    full = (diag > rcond * diag.amax(-1, keepdim=True)).all(-1)
    all_full = bool(full.all())
    if not all_full:
        eye = torch.eye(S, dtype=R.dtype, device=R.device)
        R = torch.where(full[..., None, None], R.triu(), eye)
    Rt = R.transpose(-1, -2)

    def seminormal(b: torch.Tensor) -> torch.Tensor:  # R⁻¹R⁻ᵀ b
        t = torch.linalg.solve_triangular(Rt, b.unsqueeze(-1), upper=False)
        return torch.linalg.solve_triangular(R, t, upper=True).squeeze(-1)

    # Xsᵀy = bottom·target (y = [0; target]); r = y - Xs z = [-Xt z; target - bottom·z]
    z = seminormal(bottom * target)
    r_top = (Xt @ z.unsqueeze(-1)).squeeze(-1)  # minus the upper block of r
    r_bottom = target - bottom * z
    b = bottom * r_bottom - (Xt.transpose(-1, -2) @ r_top.unsqueeze(-1)).squeeze(-1)  # Xsᵀr
    z = z + seminormal(b)
    w = z / col
    if not all_full:
        bad = (~full).nonzero(as_tuple=True)
        top = d.sqrt().unsqueeze(-1) * L  # the same products as the stacked buffer's
        X = torch.cat([top, torch.diag_embed(sq)], -2)  # [..., 2S, S]
        y = torch.cat([torch.zeros_like(target), target], -1)  # [..., 2S]
        ones = torch.ones(X[bad].shape[:-1], dtype=X.dtype, device=X.device)
        w[bad] = weighted_least_squares(ones, X[bad], y[bad], rcond)[0]
    return w


def lsd_projection(d: torch.Tensor, lsd: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Proposition 7's Ω* ``[..., e, n]`` (thesis ch. 4.2, the limit of LSLSD(λ) as λ → 1): the
    d-weighted least-squares fit Ω* = (ΦᵀDΦ)⁻¹ΦᵀD ∇ln d of the exact LSD ``lsd [..., S, n]`` on
    ``features [..., S, e]`` with weights ``d [..., S]`` (ΦᵀDΦ invertible)."""
    DPhi = d.unsqueeze(-1) * features
    return torch.linalg.solve(features.transpose(-1, -2) @ DPhi, DPhi.transpose(-1, -2) @ lsd)


def lsd_relative_error_d(d: torch.Tensor, f: torch.Tensor, f_star: torch.Tensor) -> torch.Tensor:
    """The relative error E_d[‖f* − f‖²]/E_d[‖f*‖²] ``[...]`` of an LSD estimate ``f`` to
    ``f_star`` (``[..., S, n]``, e.g. Φ Ω* of :func:`lsd_projection`) with the stationary
    weights ``d [..., S]`` (fig 4.1's criterion)."""
    num = (d * ((f_star - f) ** 2).sum(-1)).sum(-1)
    return num / (d * (f_star**2).sum(-1)).sum(-1)
