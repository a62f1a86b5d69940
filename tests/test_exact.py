"""Layer 1 (``torchrl_nsg.exact``) against independent references: finite differences, the
thesis's definitions (eq 2.8–2.11, 5.4–5.9, Theorem 3), brute-force trajectory enumeration and a
simulated chain. Everything is float64 and seeded."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from exact_helpers import (
    DTYPE,
    FD_RTOL,
    Case,
    case_id,
    fd_jacobian,
    make_case,
    record_fd,
    rel_err,
    sigmoid_pi,
    sigmoid_score,
)

from torchrl_nsg.exact import (
    analyze,
    average_reward,
    differential_action_values,
    discounted,
    expected_reward,
    hessian,
    optimal_gain,
    policy_chain,
    reward_range,
    stationary_distribution,
)
from torchrl_nsg.exact.markov import fundamental_solve

EPS = torch.finfo(DTYPE).eps


def _log_d(case: Case):
    return lambda th: stationary_distribution(policy_chain(case.P, case.pi(th))).log()


def _analyze(case: Case):
    return analyze(case.P, case.R, case.pi(), case.score())


# --------------------------------------------------------------------------------------------
# analyze(): every quantity against finite differences / its definition
# --------------------------------------------------------------------------------------------


def test_policy_gradient_matches_fd(any_case):
    out = _analyze(any_case)
    g_fd = fd_jacobian(
        lambda th: average_reward(any_case.P, any_case.R, any_case.pi(th)), any_case.theta
    )
    err = record_fd("policy_gradient vs FD of R", rel_err(out["policy_gradient"], g_fd))
    assert err < FD_RTOL
    # analyze evaluates ∇R as Σ dπ ψ (Q - V); eq 2.8 as printed, Σ dπ (ψ + ∇ln d) r̄, agrees on
    # these moderately mixing cases (it loses accuracy only near saturated policies)
    c = any_case
    d, pi = out["stationary"], c.pi()
    rbar = (c.P * c.R).sum(-1)
    eq28 = torch.einsum("sa,san,sa->n", d.unsqueeze(-1) * pi, c.score() + out["lsd"][:, None], rbar)
    assert rel_err(eq28, out["policy_gradient"]) < 1e-11


def test_lsd_matches_fd(any_case):
    out = _analyze(any_case)
    L_fd = fd_jacobian(_log_d(any_case), any_case.theta)  # [S, n]
    err = record_fd("lsd vs FD of ln d", rel_err(out["lsd"], L_fd))
    assert err < FD_RTOL
    # Σ_s d(s) ∇ln d(s) = ∇Σ d = 0: rounding level relative to the size of d·|L|
    d = out["stationary"]
    scale = (d.unsqueeze(-1) * out["lsd"].abs()).sum(0).max()
    assert (d @ out["lsd"]).abs().max() < 1e-12 * scale


def test_fisher_matrices_match_definitions(any_case):
    """F_s (eq 5.5), F̄_a (eq 5.6–5.7) and F_sa (first line of eq 5.4, Σ dπ ∇ln(dπ)∇ln(dπ)ᵀ) built
    from FD scores and FD log-distributions, independently of the LSD solver."""
    c = any_case
    out = _analyze(c)
    d, pi = out["stationary"].detach(), c.pi()
    L_fd = fd_jacobian(_log_d(c), c.theta)
    psi_fd = fd_jacobian(lambda th: c.pi(th).log(), c.theta)  # [S, A, n]

    def log_dpi(th):
        return _log_d(c)(th).unsqueeze(-1) + c.pi(th).log()

    phi_fd = fd_jacobian(log_dpi, c.theta)  # [S, A, n]
    F_s = torch.einsum("s,sm,sn->mn", d, L_fd, L_fd)
    F_a = torch.einsum("s,sa,sam,san->mn", d, pi, psi_fd, psi_fd)
    F_sa = torch.einsum("s,sa,sam,san->mn", d, pi, phi_fd, phi_fd)
    # products of two FD factors: twice the FD error budget, same tolerance
    assert record_fd("fisher_state vs eq 5.5", rel_err(out["fisher_state"], F_s)) < FD_RTOL
    assert record_fd("fisher_action vs eq 5.7", rel_err(out["fisher_action"], F_a)) < FD_RTOL
    assert (
        record_fd("fisher_state_action vs eq 5.4", rel_err(out["fisher_state_action"], F_sa))
        < FD_RTOL
    )
    # eq 5.4, second line: F_sa = F_s + F̄_a (the cross terms vanish since Σ_a π ψ = 0)
    torch.testing.assert_close(
        out["fisher_state_action"], out["fisher_state"] + out["fisher_action"], rtol=0, atol=0
    )
    # F_s is singular when n >= |S| (Σ d ∇ln d = 0): rank at most |S| - 1
    evals = torch.linalg.eigvalsh(out["fisher_state"])
    assert evals[0].abs() < 1e-12 * evals[-1]


def test_natural_gradients_solve_their_equations(any_case):
    """Kakade's NPG solves F̄_a w = ∇R and NSG solves F_sa w = ∇R to 1e-8 (the bar of
    docs/design.md#natural-gradient-solves-near-saturation), and both agree with a direct LU
    solve where the metric is well conditioned."""
    out = _analyze(any_case)
    assert out["kakade_residual"] < 1e-8
    assert out["nsg_residual"] < 1e-8
    g = out["policy_gradient"]
    n = g.shape[-1]
    for key, F_key in (("kakade_npg", "fisher_action"), ("nsg", "fisher_state_action")):
        F = out[F_key]
        # residual recomputed here, not read from the TensorDict
        assert (F @ out[key] - g).norm() / g.norm() < 1e-8
        cond = torch.linalg.cond(F).item()
        if any_case.n_states < 20:  # the direct comparison is never vacuous on the small cases
            assert cond < 1e8
        if cond < 1e8:
            w = torch.linalg.solve(F, g)
            # both solvers are backward stable: forward errors <= c·n·cond·ε each; allow 10·n·cond·ε
            assert rel_err(out[key], w) < 10 * n * cond * EPS, (key, cond)


def test_hessian_matches_fd_of_gradient(any_case):
    c = any_case
    H = hessian(c.P, c.R, lambda th: sigmoid_pi(c.features, th), c.theta)
    H_fd = fd_jacobian(
        lambda th: analyze(c.P, c.R, c.pi(th), c.score(th))["policy_gradient"], c.theta
    )
    err = record_fd("hessian vs FD of policy_gradient", rel_err(H, H_fd))
    assert err < FD_RTOL
    # double back-propagation gives a symmetric matrix up to rounding
    assert rel_err(H, H.transpose(-1, -2)) < 1e-12


def test_analyze_batched_population_matches_single():
    """A population of policies (θ [N, n]) on one MDP and a batch of MDPs give the per-element
    results (broadcast batch dims, no Python loop inside)."""
    c = make_case(5, 11)
    thetas = torch.randn(4, 5, generator=torch.Generator().manual_seed(3), dtype=DTYPE)
    out = analyze(c.P, c.R, sigmoid_pi(c.features, thetas), sigmoid_score(c.features, thetas))
    assert out.batch_size == torch.Size([4])
    for i in range(4):
        ref = analyze(c.P, c.R, c.pi(thetas[i]), c.score(thetas[i]))
        for key in ("stationary", "average_reward", "policy_gradient", "lsd", "nsg", "kakade_npg"):
            torch.testing.assert_close(out[key][i], ref[key], rtol=1e-12, atol=1e-14)
    H = hessian(c.P, c.R, lambda th: sigmoid_pi(c.features, th), thetas)
    assert H.shape == (4, 5, 5)
    H1 = hessian(c.P, c.R, lambda th: sigmoid_pi(c.features, th), thetas[2])
    torch.testing.assert_close(H[2], H1, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------------------------
# identities of the thesis
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9, 0.99, 0.999])
def test_eq_2_9_equals_eq_2_8(small_case, gamma):
    c = small_case
    out = _analyze(c)
    disc = discounted(c.P, c.R, c.pi(), c.score(), gamma)
    total = disc["biased_gradient"] + disc["lsd_term"]
    # (I - γP_π) has condition ≲ 2/(1-γ); values of size 1/(1-γ) cancel in the sum, so allow
    # 1e-12/(1-γ) relative
    assert rel_err(total, out["policy_gradient"]) < 1e-12 / (1 - gamma)
    # V_γ solves the Bellman equation and Q_γ = r̄ + γPV
    pi = c.pi()
    V, Q = disc["value"], disc["action_value"]
    torch.testing.assert_close((pi * Q).sum(-1), V, rtol=1e-12, atol=1e-12)


def test_lemma1_epsilon_bounds_angle_and_vanishes(small_case):
    c = small_case
    out = _analyze(c)
    g = out["policy_gradient"]
    _, h, _ = differential_action_values(c.P, c.R, c.pi())
    # ε(γ)/(1-γ) -> ‖Σ d ∇ln d h‖/‖∇R‖ (Laurent expansion V_γ = ρ/(1-γ) + h + O(1-γ), Σ d ∇ln d = 0)
    limit = ((out["stationary"] @ (out["lsd"] * h.unsqueeze(-1))).norm() / g.norm()).item()
    eps_prev = math.inf
    for k in range(1, 6):
        gamma = 1 - 10.0**-k
        disc = discounted(c.P, c.R, c.pi(), c.score(), gamma)
        eps = disc["epsilon"].item()
        b = disc["biased_gradient"]
        cos = (b @ g / (b.norm() * g.norm())).clamp(-1, 1).item()
        angle = math.acos(cos)
        if eps <= 1:  # the thesis's proof (appendix 1.2) divides by ‖ℓ + ∇γR‖: valid for ε ≤ 1
            assert angle <= math.acos((1 - eps) / (1 + eps)) + 1e-12
        assert eps < eps_prev
        eps_prev = eps
    # at 1-γ = 1e-5 the relative deviation from the limit is O((1-γ)·mixing time): < 1e-2 here
    assert abs(eps / 1e-5 / limit - 1) < 1e-2
    assert eps < 1e-3


def test_theorem3_regression_equals_nsg(small_case):
    """Theorem 3: min_ω Σ dπ (r̄ - (ψ + ∇ln d)ᵀω)² is solved by NSG. Independent implementation:
    normal equations with an LU solve, basis from FD of ln(dπ)."""
    c = small_case
    out = _analyze(c)
    d, pi = out["stationary"].detach(), c.pi()
    w_sa = (d.unsqueeze(-1) * pi).reshape(-1)
    phi = fd_jacobian(lambda th: _log_d(c)(th).unsqueeze(-1) + c.pi(th).log(), c.theta)
    X = phi.reshape(-1, phi.shape[-1])
    y = (c.P * c.R).sum(-1).reshape(-1)  # r̄(s, a)
    A = X.T @ (w_sa.unsqueeze(-1) * X)
    b = X.T @ (w_sa * y)
    omega = torch.linalg.solve(A, b)
    cond = torch.linalg.cond(A).item()
    # FD basis error ~1e-11 relative, amplified by cond(A); all cases here have cond < 2e6
    assert cond < 2e6
    assert rel_err(out["nsg"], omega) < max(1e-10, 1e-11 * cond)
    # the same regression solved without FD (analyze's own basis): only the solver differs
    X2 = (c.score() + out["lsd"].unsqueeze(-2)).reshape(-1, phi.shape[-1])
    A2 = X2.T @ (w_sa.unsqueeze(-1) * X2)
    omega2 = torch.linalg.solve(A2, X2.T @ (w_sa * y))
    assert rel_err(out["nsg"], omega2) < 10 * cond * EPS * X.shape[-1]


@pytest.mark.parametrize("n_states,seed", [(2, 21), (3, 22)])
@pytest.mark.parametrize("T", [1, 2, 3])
def test_eq_5_9_trajectory_fisher(n_states, seed, T):
    """F_ξT = F_s + T·F̄_a for T-step trajectories started from stationarity (eq 5.9), by
    enumerating all (S·A)^T·S trajectories: Σ p(ξ) ∇ln p(ξ) ∇ln p(ξ)ᵀ with
    ∇ln p(ξ) = ∇ln d(s₀) + Σ_t ψ(s_t, a_t) (p(s'|s, a) does not depend on θ)."""
    c = make_case(n_states, seed)
    out = _analyze(c)
    S, A = n_states, 2
    d, pi, P = out["stationary"].detach(), c.pi(), c.P
    L_fd = fd_jacobian(_log_d(c), c.theta)  # [S, n]
    psi_fd = fd_jacobian(lambda th: c.pi(th).log(), c.theta)  # [S, A, n]
    n = L_fd.shape[-1]
    F = torch.zeros(n, n, dtype=DTYPE)
    total = 0.0
    for s0 in range(S):
        for steps in itertools.product(range(S * A), repeat=T):
            p = d[s0]
            grad = L_fd[s0].clone()
            s = s0
            for sa in steps:
                a, s_next = divmod(sa, S)
                p = p * pi[s, a] * P[s, a, s_next]
                grad = grad + psi_fd[s, a]
                s = s_next
            F += p * torch.outer(grad, grad)
            total += float(p)
    assert abs(total - 1) < 1e-13
    F_ref = out["fisher_state"] + T * out["fisher_action"]
    assert record_fd(f"F_xi (eq 5.9) T={T}", rel_err(F_ref, F)) < FD_RTOL
    if T == 1:
        torch.testing.assert_close(out["fisher_state_action"], F_ref, rtol=1e-14, atol=0)


def _finite_run_variance(K: torch.Tensor, mu: torch.Tensor, f: torch.Tensor, T: int):
    """Exact variance of (1/T) Σ_{t<T} f(Y_t) for a stationary chain (kernel ``K[Y, Y]``,
    stationary ``mu[Y]``, functions ``f[Y, k]``):
    (1/T²)[T·C₀ + 2 Σ_{k=1}^{T-1} (T-k) C_k], C_k = Σ_y mu(y) f̃(y) (K^k f̃)(y)."""
    ft = f - mu @ f
    Kf = ft.clone()
    var = T * (mu @ (ft * ft))
    for k in range(1, T):
        Kf = K @ Kf
        var = var + 2 * (T - k) * (mu @ (ft * Kf))
    return var / T**2


def test_simulated_chain_matches_stationary_and_average_reward():
    """N independent chains of length T, started from d, with the policy π: the pooled state
    frequencies and the mean reward agree with ``stationary`` and ``average_reward`` within 5
    standard errors, the standard errors computed exactly for that run length (p ≈ 6e-7 each)."""
    c = make_case(7, 2)
    out = _analyze(c)
    S, A = c.n_states, 2
    d, pi = out["stationary"].detach(), c.pi()
    N, T = 4000, 500
    gen = torch.Generator().manual_seed(123)
    s = torch.multinomial(d.expand(N, S), 1, generator=gen).squeeze(-1)
    cum = c.P.reshape(S * A, S).cumsum(-1)[:, :-1]  # inverse-CDF table, [S·A, S-1]
    R_flat = c.R.reshape(-1)
    p0 = pi[:, 0]
    U = torch.rand(T, 2, N, generator=gen, dtype=DTYPE)
    counts = torch.zeros(S, dtype=DTYPE)
    reward = torch.zeros((), dtype=DTYPE)
    for t in range(T):
        counts += torch.bincount(s, minlength=S)
        a = (U[t, 0] >= p0[s]).long()
        sa = s * A + a
        s_next = (U[t, 1].unsqueeze(-1) > cum[sa]).to(DTYPE).sum(-1).long()
        reward += R_flat[sa * S + s_next].sum()
        s = s_next
    freq = counts / (N * T)
    r_mean = reward / (N * T)

    # states: chain P_π, f = indicators
    P_pi = policy_chain(c.P, pi)
    var_s = _finite_run_variance(P_pi, d, torch.eye(S, dtype=DTYPE), T) / N
    assert ((freq - d).abs() <= 5 * var_s.sqrt()).all(), (freq - d) / var_s.sqrt()
    # rewards r(s_t, a_t, s_{t+1}): chain on triples y = (s, a, s'), K(y, y') = [s'=s₂'] π(a'|s₂') p
    Y = S * A * S
    mu = (d.unsqueeze(-1) * pi).unsqueeze(-1) * c.P  # [S, A, S]
    step = pi.unsqueeze(-1) * c.P  # [s', a', s'']
    nxt = (torch.eye(S, dtype=DTYPE)[:, :, None, None] * step).reshape(S, Y)  # s' -> (s', a', s'')
    K = nxt[torch.arange(Y) % S]  # row y = (s, a, s') continues from s' = y mod S
    assert (K.sum(-1) - 1).abs().max() < 1e-14
    var_r = _finite_run_variance(K, mu.reshape(-1), R_flat.unsqueeze(-1), T) / N
    assert abs(r_mean - out["average_reward"]) <= 5 * var_r.sqrt().item()
    assert abs(mu.sum() - 1) < 1e-14


# --------------------------------------------------------------------------------------------
# stationary_distribution
# --------------------------------------------------------------------------------------------


def test_stationary_two_state_tiny():
    a, b = 1e-9, 0.37
    P = torch.tensor([[1 - a, a], [b, 1 - b]], dtype=DTYPE)
    ref = torch.tensor([b, a], dtype=DTYPE) / (a + b)
    for P_in in (P, P.clone().requires_grad_(True)):  # also through the differentiable path
        d = stationary_distribution(P_in).detach()
        assert ((d - ref).abs() / ref).max() < 1e-10


def test_stationary_birth_death_tiny():
    """Birth–death chain with d ∝ Π p_i/q_{i+1} (closed form, products only: relative accuracy
    ~S·ε), smallest d ≈ 1e-13."""
    S = 9
    i = torch.arange(S, dtype=DTYPE)
    up = 0.01 * (1 + i / 10)  # p(i -> i+1)
    down = 0.9 - 0.02 * i  # p(i -> i-1)
    P = torch.zeros(S, S, dtype=DTYPE)
    for k in range(S):
        if k + 1 < S:
            P[k, k + 1] = up[k]
        if k > 0:
            P[k, k - 1] = down[k]
        P[k, k] = 1 - P[k].sum()
    ratios = torch.cat([torch.ones(1, dtype=DTYPE), torch.cumprod(up[:-1] / down[1:], 0)])
    ref = ratios / ratios.sum()
    assert ref.min() < 1e-12
    d = stationary_distribution(P)
    assert ((d - ref).abs() / ref).max() < 1e-10
    d = stationary_distribution(P.clone().requires_grad_(True)).detach()
    assert ((d - ref).abs() / ref).max() < 1e-10


def test_stationary_refuses_two_recurrent_classes():
    P = torch.tensor(
        [[0.5, 0.5, 0, 0], [0.5, 0.5, 0, 0], [0, 0, 0.2, 0.8], [0, 0, 0.3, 0.7]], dtype=DTYPE
    )
    with pytest.raises(ValueError, match=r"^P_pi"):
        stationary_distribution(P)
    # in a batch, one bad chain is enough
    good = torch.full((4, 4), 0.25, dtype=DTYPE)
    with pytest.raises(ValueError, match="recurrent class"):
        stationary_distribution(torch.stack([good, P]))
    with pytest.raises(ValueError, match=r"^P_pi"):
        stationary_distribution(torch.ones(3, 4, dtype=DTYPE) / 4)


def _reducible_chain(gen: torch.Generator, S: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random chain whose first k states form the recurrent class, the others transient (each
    leads to a lower index), and the exact d (solve on the recurrent block)."""
    M = torch.rand(S, S, generator=gen, dtype=DTYPE) * (torch.rand(S, S, generator=gen) < 0.5)
    M[:k, k:] = 0
    for i in range(k):
        M[i, (i + 1) % k] += 0.3
    for i in range(k, S):
        M[i, i - 1] += 0.3
        M[i, i] = M[i, i].clamp_max(0.5)
    P = M / M.sum(-1, keepdim=True)
    B = torch.eye(k, dtype=DTYPE) - P[:k, :k].T
    B[-1] = 1
    rhs = torch.zeros(k, dtype=DTYPE)
    rhs[-1] = 1
    d = torch.zeros(S, dtype=DTYPE)
    d[:k] = torch.linalg.solve(B, rhs)
    return P, d


def test_stationary_with_transient_states():
    """Chains with one recurrent class and transient states in every position of the ordering:
    d = 0 exactly on transient states (GTH without subtractions keeps structural zeros)."""
    # transient states first, recurrent last; leaving state 1 to the lower states is rare
    P = torch.tensor(
        [
            [0.0, 0.5, 0, 0.5, 0],
            [1e-3, 0.899, 0, 0.1, 0],
            [0.5, 0.4, 0, 0.1, 0],
            [0, 0, 0, 0.5, 0.5],
            [0, 0, 0, 0.3, 0.7],
        ],
        dtype=DTYPE,
    )
    d = stationary_distribution(P)
    torch.testing.assert_close(d, torch.tensor([0, 0, 0, 3 / 8, 5 / 8], dtype=DTYPE))
    assert (d[:3] == 0).all()
    gen = torch.Generator().manual_seed(5)
    for _ in range(60):
        S = int(torch.randint(2, 9, (1,), generator=gen))
        k = int(torch.randint(1, S + 1, (1,), generator=gen))
        P, ref = _reducible_chain(gen, S, k)
        perm = torch.randperm(S, generator=gen)
        Pp, refp = P[perm][:, perm], ref[perm]
        for P_in in (Pp, Pp.clone().requires_grad_(True)):
            d = stationary_distribution(P_in).detach()
            assert torch.isfinite(d).all()
            assert (d[refp == 0] == 0).all()
            assert (d - refp).abs().max() < 1e-13


def _param_chain(theta: torch.Tensor) -> torch.Tensor:
    """A smooth 5-state chain family P(θ) = softmax(W₀ + Σ_k θ_k W_k) row-wise, θ ∈ R³."""
    g = torch.Generator().manual_seed(9)
    W = torch.randn(4, 5, 5, generator=g, dtype=DTYPE)
    logits = W[0] + torch.einsum("k,kij->ij", theta, W[1:])
    return torch.softmax(logits, -1)


def test_stationary_autograd_first_and_second_derivatives():
    theta = torch.tensor([0.3, -0.7, 1.1], dtype=DTYPE)
    c = torch.tensor([1.0, -2.0, 0.5, 3.0, -1.0], dtype=DTYPE)

    def d_of(th):
        return stationary_distribution(_param_chain(th))

    J = torch.autograd.functional.jacobian(d_of, theta)  # [S, 3]
    J_fd = fd_jacobian(d_of, theta)
    assert record_fd("stationary autograd Jacobian", rel_err(J, J_fd)) < FD_RTOL

    def f(th):  # a nonlinear scalar of d
        return c @ stationary_distribution(_param_chain(th)).log()

    H = torch.autograd.functional.hessian(f, theta)

    def grad_f(th):
        th = th.clone().requires_grad_(True)
        with torch.enable_grad():
            (g,) = torch.autograd.grad(f(th), th)
        return g

    H_fd = fd_jacobian(grad_f, theta)
    assert record_fd("stationary autograd Hessian", rel_err(H, H_fd)) < FD_RTOL


def test_stationary_batched_and_fundamental_solve():
    gen = torch.Generator().manual_seed(2)
    P = torch.softmax(torch.randn(2, 3, 6, 6, generator=gen, dtype=DTYPE), -1)
    d = stationary_distribution(P)
    assert d.shape == (2, 3, 6)
    # dᵀP = dᵀ and Σ d = 1 to rounding
    assert (torch.einsum("...s,...st->...t", d, P) - d).abs().max() < 1e-15
    assert (d.sum(-1) - 1).abs().max() < 1e-15
    for i, j in itertools.product(range(2), range(3)):
        torch.testing.assert_close(d[i, j], stationary_distribution(P[i, j]), rtol=0, atol=0)
    rhs = torch.randn(2, 3, 6, 2, generator=gen, dtype=DTYPE)
    rhs = rhs - torch.einsum("...s,...sk->...k", d, rhs).unsqueeze(-2)
    x = fundamental_solve(P, d, rhs)
    eye = torch.eye(6, dtype=DTYPE)
    assert ((eye - P) @ x - rhs).abs().max() < 1e-13
    assert torch.einsum("...s,...sk->...k", d, x).abs().max() < 1e-13


# --------------------------------------------------------------------------------------------
# reward_range / optimal_gain
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states", [3, 4, 5, 6, 7, 8])
def test_reward_range_enumeration_agrees_with_policy_iteration(n_states):
    from torchrl_nsg.envs.generators import random_mdp

    gen = torch.Generator().manual_seed(40 + n_states)
    m = random_mdp(n_states, batch_shape=3, generator=gen, normalize=False)
    lo_e, hi_e = reward_range(m.P, m.R, method="enumerate")
    lo_p, hi_p = reward_range(m.P, m.R, method="policy_iteration")
    # both are exact (linear solves on O(1) rewards): rounding-level agreement
    torch.testing.assert_close(lo_e, lo_p, rtol=0, atol=1e-12)
    torch.testing.assert_close(hi_e, hi_p, rtol=0, atol=1e-12)
    assert (lo_e < hi_e).all()


def test_reward_range_rejects_unknown_method():
    c = make_case(3, 0)
    with pytest.raises(ValueError, match=r"^method"):
        reward_range(c.P, c.R, method="simplex")


@pytest.mark.parametrize("n_states,seed", [(4, 50), (7, 51)])
def test_normalized_rewards_lie_in_unit_interval(n_states, seed):
    """After random_mdp's normalization (enumeration for 4 states, policy iteration for 7),
    R(θ) ∈ [0, 1] for random θ, and near-deterministic policies built from the optimal actions of
    policy iteration reach 1 (and 0 for the pessimal ones) to 1e-6."""
    from torchrl_nsg.envs.generators import random_mdp

    gen = torch.Generator().manual_seed(seed)
    m = random_mdp(n_states, batch_shape=3, generator=gen)
    thetas = 3.0 * torch.randn(200, 3, n_states, generator=gen, dtype=DTYPE)
    Rv = average_reward(m.P, m.R, sigmoid_pi(m.features, thetas))  # [200, 3]
    assert Rv.min() >= -1e-12 and Rv.max() <= 1 + 1e-12
    for sign, target in ((1.0, 1.0), (-1.0, 0.0)):
        _, mu = optimal_gain(m.P, sign * m.R)  # [3, S] optimal (pessimal) actions
        logits = 40.0 * (1.0 - 2.0 * mu.to(DTYPE))  # action 0 <=> σ(logit) ≈ 1
        theta = torch.linalg.solve(m.features, logits.unsqueeze(-1)).squeeze(-1)
        Rdet = average_reward(m.P, m.R, sigmoid_pi(m.features, theta))
        assert ((Rdet - target).abs() < 1e-6).all(), Rdet


def test_analyze_natural_and_check_options():
    c = make_case(3, 0)
    full = _analyze(c)
    none = analyze(c.P, c.R, c.pi(), c.score(), natural=())
    assert "nsg" not in none.keys() and "kakade_npg" not in none.keys()
    only = analyze(c.P, c.R, c.pi(), c.score(), natural=("nsg",), check=False)
    assert "kakade_npg" not in only.keys()
    # same solve; LAPACK may round differently between calls (memory alignment): a few ulps
    torch.testing.assert_close(only["nsg"], full["nsg"], rtol=1e-13, atol=0)
    torch.testing.assert_close(none["policy_gradient"], full["policy_gradient"], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"^natural"):
        analyze(c.P, c.R, c.pi(), c.score(), natural=("newton",))
    with pytest.raises(ValueError, match=r"^gamma"):
        discounted(c.P, c.R, c.pi(), c.score(), 1.0)


def test_deterministic_gains_periodic_and_multichain():
    """Gains of deterministic policies via the Cesàro limit: a periodic 3-cycle earns the mean of
    its rewards; with two closed classes each state gets its own class's gain."""
    from torchrl_nsg.exact import deterministic_gains, limiting_matrix

    P = torch.zeros(3, 1, 3, dtype=DTYPE)
    P[0, 0, 1] = P[1, 0, 2] = P[2, 0, 0] = 1.0
    R = torch.zeros(3, 1, 3, dtype=DTYPE)
    R[0, 0, 1], R[1, 0, 2], R[2, 0, 0] = 3.0, -1.0, 1.0
    g, h = deterministic_gains(P, R, torch.zeros(3, dtype=torch.long))
    torch.testing.assert_close(g, torch.full((3,), 1.0, dtype=DTYPE), rtol=0, atol=1e-14)
    # bias: h(s) = r(s) - g + h(next), Σ h = 0 (P* h = 0)
    torch.testing.assert_close(h.sum(), torch.zeros((), dtype=DTYPE), rtol=0, atol=1e-13)
    torch.testing.assert_close(h[0], 3.0 - 1.0 + h[1], rtol=0, atol=1e-13)
    two = torch.eye(2, dtype=DTYPE).unsqueeze(-2)  # two absorbing states
    R2 = torch.tensor([[[2.0, 0.0]], [[0.0, -1.0]]], dtype=DTYPE)
    g2, _ = deterministic_gains(two, R2, torch.zeros(2, dtype=torch.long))
    torch.testing.assert_close(g2, torch.tensor([2.0, -1.0], dtype=DTYPE), rtol=0, atol=1e-14)
    torch.testing.assert_close(
        limiting_matrix(P[:, 0]), torch.full((3, 3), 1 / 3, dtype=DTYPE), rtol=0, atol=1e-14
    )


# --------------------------------------------------------------------------------------------
# saturated policies (logits up to ±40): accuracy against a 50-digit reference
# --------------------------------------------------------------------------------------------


def _saturated(n_states: int, seed: int):
    """random_mdp with logits u_s = ±40·U(0.5, 1) (θ = Φ⁻¹u): some d(s) down to 1e-25."""
    from torchrl_nsg.envs.generators import random_mdp

    m = random_mdp(n_states, generator=torch.Generator().manual_seed(seed))
    gen = torch.Generator().manual_seed(100 + seed)
    mag = 40 * (0.5 + 0.5 * torch.rand(n_states, generator=gen, dtype=DTYPE))
    u = mag * torch.sign(torch.randn(n_states, generator=gen, dtype=DTYPE))
    theta = torch.linalg.solve(m.features, u)
    return m, theta, m.features @ theta


# (S, seed): some d(s) reach 2e-11, 3e-7, 5e-17, 7e-18 and 8e-25. Observed errors of the
# logit-coordinate NSG are ≤ 2e-14 (≤ 1e-15 for Kakade's NPG); without weighted_least_squares's
# semi-normal correction the pivoted QR alone was off by up to 2e-5 on the last case, and varied
# from call to call with LAPACK's memory alignment. 1e-12 leaves two orders of margin.
SATURATED = [(6, 0), (8, 0), (8, 5), (8, 2), (8, 4)]


@pytest.mark.parametrize("n_states,seed", SATURATED)
def test_saturated_policy_against_high_precision(n_states, seed):
    """Near-deterministic policies (logits ±20…±40): ∇R in θ and logit coordinates, and Kakade's
    NPG and NSG solved in logit coordinates u = Φθ (the way
    docs/design.md#natural-gradient-solves-near-saturation prescribes for square features), to
    1e-12 against mpmath at 50 digits."""
    pytest.importorskip("mpmath")
    from exact_helpers import logit_score, mp_logit_reference

    m, theta, u = _saturated(n_states, seed)
    d_ref, g_ref, nsg_ref, kak_ref = mp_logit_reference(m.P, m.R, u)
    pi = torch.stack([torch.sigmoid(u), torch.sigmoid(-u)], -1)
    out_u = analyze(m.P, m.R, pi, logit_score(pi))
    # GTH keeps relative accuracy in every state
    assert ((out_u["stationary"] - d_ref).abs() / d_ref).max() < 1e-13
    # ∇R is evaluated as Σ dπ ψ (Q - V): componentwise accurate in logit coordinates, and
    # normwise accurate in θ coordinates (eq 2.8's Σ dπ (ψ + ∇ln d) r̄ is off by up to 2e-4 here)
    assert ((out_u["policy_gradient"] - g_ref).abs() / g_ref.abs()).max() < 1e-12
    out_th = analyze(m.P, m.R, sigmoid_pi(m.features, theta), sigmoid_score(m.features, theta))
    assert rel_err(out_th["policy_gradient"], m.features.T @ g_ref) < 1e-12
    assert rel_err(out_u["kakade_npg"], kak_ref) < 1e-12
    assert rel_err(out_u["nsg"], nsg_ref) < 1e-12
    assert out_u["kakade_residual"] < 1e-12 and out_u["nsg_residual"] < 1e-12
    # mapped back to θ (w_θ = Φ⁻¹ w_u; cond(Φ) < 1e3 here)
    nsg_theta = torch.linalg.solve(m.features, out_u["nsg"])
    assert rel_err(nsg_theta, torch.linalg.solve(m.features, nsg_ref)) < 1e-11


def test_weighted_least_squares_column_scaling_and_min_norm():
    """A full-rank problem whose columns differ in scale by 1e-20 is solved to rounding level in
    every component (an unscaled pseudo-inverse with cutoff 1e-12 would drop the small ones);
    a rank-deficient one gets the minimum-norm solution (= pinv)."""
    from torchrl_nsg.exact import weighted_least_squares

    gen = torch.Generator().manual_seed(0)
    m, n = 12, 4
    B0 = torch.randn(m, n, generator=gen, dtype=DTYPE)
    scale = torch.tensor([1.0, 1e-6, 1e-13, 1e-20], dtype=DTYPE)
    w_true = torch.tensor([0.5, -2.0, 3.0, 1.5], dtype=DTYPE) / scale
    weights = torch.rand(m, generator=gen, dtype=DTYPE) + 0.1
    basis = B0 * scale
    target = basis @ w_true
    w, rank = weighted_least_squares(weights, basis, target)
    assert rank.item() == n
    assert ((w - w_true).abs() / w_true.abs()).max() < 1e-12
    # rank deficient: the last column repeats the first
    basis2 = torch.cat([B0[:, :3], B0[:, :1]], -1)
    y = torch.randn(m, generator=gen, dtype=DTYPE)
    w2, rank2 = weighted_least_squares(weights, basis2, y)
    assert rank2.item() == 3
    sw = weights.sqrt()
    ref = torch.linalg.pinv(sw.unsqueeze(-1) * basis2) @ (sw * y)
    torch.testing.assert_close(w2, ref, rtol=1e-12, atol=1e-14)
    # batched: one full-rank and one rank-deficient problem together
    wb, rb = weighted_least_squares(
        weights.expand(2, m), torch.stack([basis, basis2]), torch.stack([target, y])
    )
    assert rb.tolist() == [4, 3]
    assert ((wb[0] - w_true).abs() / w_true.abs()).max() < 1e-12
    torch.testing.assert_close(wb[1], ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(
    "theta,nsg_tol",
    [((15.5, 26.0), 1e-8), ((23.4, 41.9), 1e-5), ((40.0, -30.0), 1e-8), ((50.0, 50.0), None)],
)
def test_kakade_two_state_near_decomposable(theta, nsg_tol):
    """Both self-loops near 1 (θ = (50, 50): leaving probabilities 2e-22, where I - P + 1dᵀ is
    singular in float64): d, ∇ln d, ∇R and Kakade's NPG stay exact against closed forms and a
    50-digit reference. NSG's accuracy degrades as both states saturate — F_sa's small
    eigenvalue is F̄_a's 1e-22 next to F_s's 0.5 — and at (50, 50) it is not representable in
    float64 (only finiteness is asserted there)."""
    pytest.importorskip("mpmath")
    from exact_helpers import mp_logit_reference

    from torchrl_nsg.envs.generators import kakade_two_state

    m = kakade_two_state()
    th = torch.tensor(theta, dtype=DTYPE)
    out = analyze(m.P, m.R, sigmoid_pi(m.features, th), sigmoid_score(m.features, th))
    a, b = torch.sigmoid(-th[0]), torch.sigmoid(-th[1])  # leave s1, leave s2
    na, nb = torch.sigmoid(th[0]), torch.sigmoid(th[1])  # 1 - a, 1 - b without rounding
    d_ref = torch.stack([b, a]) / (a + b)
    L_ref = torch.stack(
        [
            torch.stack([a * na / (a + b), -nb * a / (a + b)]),
            torch.stack([-na * b / (a + b), b * nb / (a + b)]),
        ]
    )
    assert ((out["stationary"] - d_ref).abs() / d_ref).max() < 1e-14
    # normwise: every entry carries an absolute error of ~ε·max|∇ln d| (tiny entries of the
    # frequent state, 1e-8 at (15.5, 26), are only that accurate)
    assert rel_err(out["lsd"], L_ref) < 1e-14
    _, g_mp, nsg_mp, kak_mp = mp_logit_reference(m.P, m.R, th)  # features = I: θ = logits
    assert rel_err(out["policy_gradient"], g_mp) < 1e-12
    assert rel_err(out["kakade_npg"], kak_mp) < 1e-12
    assert torch.isfinite(out["nsg"]).all()
    if nsg_tol is not None:
        assert rel_err(out["nsg"], nsg_mp) < nsg_tol


def test_fundamental_solve_nearly_decomposable():
    """Two blocks coupled with probability 1e-20: (I - P + 1dᵀ)x = rhs is solved by state
    reduction to full accuracy (the dense matrix is singular in float64); the closed form is
    x = (rhs₀/ε)(d₁, -d₀) for a two-state chain with leaving probabilities ε, ε."""
    eps = 1e-20
    P = torch.tensor([[1 - eps, eps], [eps, 1 - eps]], dtype=DTYPE)
    P[0, 0] = P[1, 1] = 1.0  # what float64 stores
    d = torch.tensor([0.5, 0.5], dtype=DTYPE)
    rhs = torch.tensor([[3e-21], [-3e-21]], dtype=DTYPE)
    x = fundamental_solve(P, d, rhs)
    torch.testing.assert_close(x, torch.tensor([[0.15], [-0.15]], dtype=DTYPE), rtol=1e-14, atol=0)
    # an inconsistent rhs keeps the dense formula's meaning: dᵀx = dᵀrhs
    rhs2 = torch.tensor([[1.0], [0.0]], dtype=DTYPE)
    Pm = torch.tensor([[0.3, 0.7], [0.6, 0.4]], dtype=DTYPE)
    dm = torch.tensor([6 / 13, 7 / 13], dtype=DTYPE)
    dense = torch.linalg.solve(torch.eye(2, dtype=DTYPE) - Pm + dm.unsqueeze(-2), rhs2)
    torch.testing.assert_close(fundamental_solve(Pm, dm, rhs2), dense, rtol=1e-14, atol=1e-15)
    # differentiable: gradients are those of the dense solve
    Pg = Pm.clone().requires_grad_(True)
    fundamental_solve(Pg, dm, rhs2).sum().backward()
    Pr = Pm.clone().requires_grad_(True)
    torch.linalg.solve(torch.eye(2, dtype=DTYPE) - Pr + dm.unsqueeze(-2), rhs2).sum().backward()
    torch.testing.assert_close(Pg.grad, Pr.grad, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("params", [(3, 0, "theta0"), (7, 3, "random")], ids=case_id)
def test_analyze_is_differentiable(params):
    """Autograd through analyze (GTH and state-reduction values with dense-solve derivatives,
    the least-squares solves) agrees with FD. The natural gradients' derivatives go through
    solves with cond(F) up to 5e4 here, hence 1e-7 rather than FD_RTOL (observed ≤ 3e-10)."""
    c = make_case(*params)

    def f(th, key):
        return analyze(c.P, c.R, c.pi(th), c.score(th))[key]

    tols = {"policy_gradient": FD_RTOL, "lsd": FD_RTOL, "nsg": 1e-7, "kakade_npg": 1e-7}
    for key, tol in tols.items():
        J = torch.autograd.functional.jacobian(lambda th, key=key: f(th, key), c.theta.clone())
        J_fd = fd_jacobian(lambda th, key=key: f(th, key), c.theta)
        assert record_fd(f"autograd of analyze[{key}]", rel_err(J, J_fd)) < tol


# --------------------------------------------------------------------------------------------
# one elimination per step: the backward chain's solves on P_π's factors; the logit closed forms
# --------------------------------------------------------------------------------------------


def test_reversed_solve_on_the_forward_factors_equals_eliminating_the_backward_chain():
    """The LSD's backward chain Q = D⁻¹PᵀD solved with the transposed factors of P's elimination
    (markov._Factors.solve_reversed_fundamental) equals fundamental_solve on Q itself (its own
    elimination) to rounding; the single-right-hand-side substitution equals LAPACK's triangular
    solves on the same factors. Well-mixing chains: measured 3e-16 and 2e-16 (residual 4e-15),
    bounds 1e-12 (1e-13)."""
    from torchrl_nsg.exact.markov import _factorize

    gen = torch.Generator().manual_seed(7)
    P = torch.softmax(3 * torch.randn(5, 9, 9, generator=gen, dtype=DTYPE), -1)
    d, fac = _factorize(P, stationary=True)
    torch.testing.assert_close(d, stationary_distribution(P), rtol=1e-14, atol=0)
    Q = (d.unsqueeze(-1) * P).transpose(-1, -2) / d.unsqueeze(-1)
    rhs = torch.randn(5, 9, 4, generator=gen, dtype=DTYPE)
    rhs = rhs - (d.unsqueeze(-1) * rhs).sum(-2, keepdim=True)
    x_ref = fundamental_solve(Q, d, rhs)
    x = fac.solve_reversed_fundamental(d, d.unsqueeze(-1) * rhs)
    assert rel_err(x, x_ref) < 1e-12
    b = torch.randn(5, 9, 2, generator=gen, dtype=DTYPE)
    b = b - (d.unsqueeze(-1) * b).sum(-2, keepdim=True)
    both = fac.solve(b)  # k = 2: LAPACK on the one-matrix factors
    one = fac.solve(b[..., :1].contiguous())  # k = 1: substitution in the batch-innermost layout
    assert rel_err(one, both[..., :1]) < 1e-12
    assert ((torch.eye(9, dtype=DTYPE) - P) @ one - b[..., :1]).abs().max() < 1e-13


@pytest.mark.parametrize(
    "n_states,seed,scale", [(8, 4, 40.0), (10, 1, 40.0), (8, 4, 50.0), (10, 1, 50.0)]
)
def test_logit_closed_forms_against_high_precision(n_states, seed, scale):
    """The learners' logit-coordinate path (one elimination of P_π for d, h and the LSD) at logits
    up to the study's bound ±50 (d(s) down to 4e-31) against mpmath at 50 digits. Measured: ∇R
    and Kakade ≤ 1.3e-14, NSG ≤ 1e-11 (10 states, logits ±40; 9e-13 at ±50); bounds 1e-12 and
    1e-10."""
    pytest.importorskip("mpmath")
    from exact_helpers import mp_logit_reference

    from torchrl_nsg.envs.generators import random_mdp
    from torchrl_nsg.exact.analysis import sigmoid_logit_terms

    m = random_mdp(n_states, generator=torch.Generator().manual_seed(seed))
    gen = torch.Generator().manual_seed(100 + seed)
    mag = scale * (0.5 + 0.5 * torch.rand(n_states, generator=gen, dtype=DTYPE))
    u = mag * torch.sign(torch.randn(n_states, generator=gen, dtype=DTYPE))
    d_ref, g_ref, nsg_ref, kak_ref = mp_logit_reference(m.P, m.R, u)
    pi = torch.stack([torch.sigmoid(u), torch.sigmoid(-u)], -1)
    out = sigmoid_logit_terms(m.P, expected_reward(m.P, m.R), pi, natural=("kakade_npg", "nsg"))
    assert ((out["stationary"] - d_ref).abs() / d_ref).max() < 1e-13
    assert rel_err(out["grad"], g_ref) < 1e-12
    assert rel_err(out["kakade_npg"], kak_ref) < 1e-12
    assert rel_err(out["nsg"], nsg_ref) < 1e-10


@pytest.mark.parametrize("n_states,scale", [(6, 1.0), (12, 1.0), (12, 8.0)])
def test_nsg_logit_structured_products_match_full_design(n_states, scale):
    """The learners' NSG solve (the design's diagonal lower block and zero target block used in
    the semi-normal products, a clipped coordinate included) against the full-design
    least squares of :func:`weighted_least_squares` on X = [√d L; diag(√(dc))]: relative 1e-12;
    and the action-by-action :func:`policy_chain` equals the broadcast sum bit for bit."""
    from torchrl_nsg.envs.generators import random_mdp
    from torchrl_nsg.exact import DEFAULT_RCOND, weighted_least_squares
    from torchrl_nsg.exact.analysis import _nsg_logit, sigmoid_logit_terms

    m = random_mdp(n_states, batch_shape=(5,), generator=torch.Generator().manual_seed(n_states))
    u = scale * torch.randn(5, n_states, generator=torch.Generator().manual_seed(7), dtype=DTYPE)
    pi = torch.stack([torch.sigmoid(u), torch.sigmoid(-u)], -1)
    assert torch.equal(policy_chain(m.P, pi), (pi.unsqueeze(-1) * m.P).sum(-2))
    free = torch.ones(5, n_states, dtype=torch.bool)
    free[0, 1] = False  # a clipped logit: its entry of the minimum-norm direction is 0
    out = sigmoid_logit_terms(m.P, expected_reward(m.P, m.R), pi, natural=("nsg",), free=free)
    d, L, delta = out["stationary"], out["lsd"], out["delta"]
    dc = d * torch.where(free, pi[..., 0] * pi[..., 1], torch.zeros_like(d))
    w = _nsg_logit(d, dc, L, delta, DEFAULT_RCOND)
    assert torch.equal(w, out["nsg"])
    X = torch.cat([d.sqrt().unsqueeze(-1) * L, torch.diag_embed(dc.sqrt())], -2)
    y = torch.cat([torch.zeros_like(dc), dc.sqrt() * delta], -1)
    w_ref, _ = weighted_least_squares(torch.ones_like(y), X, y)
    assert w[0, 1] == 0.0
    assert rel_err(w, w_ref) < 1e-12


def test_in_place_factor_matrix_solves_and_hessian_equal_the_out_of_place_formulas():
    """The factor matrix built in place, the triangular solves that overwrite their column-major
    right-hand side and the logit Hessian assembled in place equal the out-of-place formulas bit
    for bit (same operations on the same operands; the Hessian in L's layout, which the products
    with Φ read, so that the pseudo-Newton step is unchanged too); a right-hand side in another
    layout is left untouched."""
    from torchrl_nsg.envs.generators import random_mdp
    from torchrl_nsg.exact.analysis import sigmoid_logit_terms
    from torchrl_nsg.exact.markov import _factorize, _fundamental_factored, _solve_triangular

    m = random_mdp(9, batch_shape=(6,), generator=torch.Generator().manual_seed(3))
    u = 4 * torch.randn(6, 9, generator=torch.Generator().manual_seed(4), dtype=DTYPE)
    pi = torch.stack([torch.sigmoid(u), torch.sigmoid(-u)], -1)
    P_pi = policy_chain(m.P, pi)
    d, fac = _factorize(P_pi, stationary=True)
    A, s = fac.A, fac.exit_mass[:, :6].T.clamp_min(torch.finfo(DTYPE).tiny)
    M_ref = A.reshape(81, -1)[:, :6].T.reshape(6, 9, 9)
    M_ref = torch.where(torch.ones(9, 9).triu(1).bool(), M_ref / s.unsqueeze(-2), M_ref).neg()
    M_ref.diagonal(dim1=-2, dim2=-1).copy_(s)
    M_ref[:, 0, 0] = 1.0
    M = fac.matrix()
    assert torch.equal(M, M_ref)
    B = torch.randn(6, 4, 9, generator=torch.Generator().manual_seed(5), dtype=DTYPE).mT
    ref = torch.linalg.solve_triangular(M.mT, B, upper=True)
    B_in = B.clone(memory_format=torch.preserve_format)
    x = _solve_triangular(M.mT, B_in, upper=True)
    assert torch.equal(x, ref) and x.data_ptr() == B_in.data_ptr()
    B_row = B.contiguous()
    x = _solve_triangular(M.mT, B_row, upper=True)
    assert torch.equal(x, ref) and torch.equal(B_row, B)
    out = sigmoid_logit_terms(m.P, expected_reward(m.P, m.R), pi, hessian=True)
    L, delta, grad = out["lsd"], out["delta"], out["grad"]
    c = pi[..., 0] * pi[..., 1]
    dc = d * c
    X = _fundamental_factored(fac, d, torch.diag_embed(c * delta) - grad.unsqueeze(-2))
    D = m.P[..., 0, :] - m.P[..., 1, :]
    H = dc.unsqueeze(-1) * (L * delta.unsqueeze(-1) + D @ X)
    H = H + torch.diag_embed(dc * (pi[..., 1] - pi[..., 0]) * delta)
    H_ref = 0.5 * (H + H.transpose(-1, -2))
    assert torch.equal(out["hessian"], H_ref) and out["hessian"].stride() == H_ref.stride()


def test_solves_run_in_their_right_hand_side_and_equal_the_out_of_place_formulas():
    """``_fundamental_factored`` (|S| columns written in the solves' layout, solved in place and
    centred in place), ``solve_reversed_fundamental(overwrite=True)`` (run in the caller's
    column-major temporary) and the solves after ``drop_elimination`` equal the out-of-place
    formulas bit for bit (same operations on the same operands); a single column needs the
    released elimination and is refused."""
    from torchrl_nsg.envs.generators import random_mdp
    from torchrl_nsg.exact.markov import _factorize, _fundamental_factored

    m = random_mdp(9, batch_shape=(6,), generator=torch.Generator().manual_seed(3))
    u = 4 * torch.randn(6, 9, generator=torch.Generator().manual_seed(4), dtype=DTYPE)
    pi = torch.stack([torch.sigmoid(u), torch.sigmoid(-u)], -1)
    P_pi = policy_chain(m.P, pi)
    d, fac = _factorize(P_pi, stationary=True)
    dd = d.unsqueeze(-1)
    rhs = torch.randn(6, 9, 9, generator=torch.Generator().manual_seed(5), dtype=DTYPE)
    c = (dd * rhs).sum(-2, keepdim=True)
    y = fac.solve(rhs - c)
    x_ref = y - (dd * y).sum(-2, keepdim=True) + c
    assert torch.equal(_fundamental_factored(fac, d, rhs), x_ref)
    g = (dd * rhs).mT.contiguous().mT  # column-major, as the NSG step's right-hand side
    MT = fac.matrix().mT
    cg = g.sum(-2, keepdim=True)
    z = torch.linalg.solve_triangular(MT, torch.addcmul(g, dd, cg, value=-1.0), upper=True)
    z[..., 0, :] = 0.0
    z = torch.linalg.solve_triangular(MT, z, upper=False, unitriangular=True)
    L_ref = torch.addcdiv(cg - z.sum(-2, keepdim=True), z, dd)
    g_row = (dd * rhs).contiguous()
    assert torch.equal(fac.solve_reversed_fundamental(d, g_row), L_ref)
    assert torch.equal(g_row, dd * rhs)  # not overwritten by default
    L = fac.solve_reversed_fundamental(d, g, overwrite=True)
    assert torch.equal(L, L_ref) and L.data_ptr() == g.data_ptr()
    _, fac2 = _factorize(P_pi)
    fac2.drop_elimination()
    assert fac2.A is None
    assert torch.equal(_fundamental_factored(fac2, d, rhs), x_ref)
    with pytest.raises(RuntimeError, match="one column"):
        fac2.solve(rhs[..., :1] - c[..., :1])
