"""Extended NTD (Fig. 3.9): NTD with the baseline-adjusting auxiliary function B̂(s) = bᵀφ(s).

* Variance reduction on the three-state MDP with the inadequate policy (tables 3.5/3.6,
  ``three_state()``, its 2-dim features for the policy, V̂ and B̂): a population of learners, NTD
  and extended NTD fed the same trajectories (common random numbers), held policy.
* With α_b = 0 (B̂ ≡ 0) the loss is NTD bit for bit.
* ĉ(π) and the b recursion against Fig. 3.9 written out by hand.
"""

from __future__ import annotations

import pytest
import torch
from stream_helpers import drive_by_collector, small_slice
from tensordict import TensorDict
from test_value_critic import DTYPE, GAMMA, L, S, assert_same_state

from torchrl_nsg.modules import SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives import NTDLoss
from torchrl_nsg.objectives.extended_ntd import ExtendedNTDLoss


def td_critic(pop, n=S, gamma=GAMMA):
    return TDLambdaValueCritic(n, alpha_v=0.2, gamma=gamma, lam=0.5, population_shape=pop)


NTD_VARIANTS = {
    "plain": dict(lam_w=0.0, beta=1.0, alpha_w=0.2),
    "traces": dict(lam_w=0.6, beta=0.9, alpha_w=0.2),
    "normalized": dict(lam_w=0.6, beta=0.95, alpha_w=0.1, normalize_step=True, norm_forgetting=0.9),
}


@pytest.mark.parametrize("name", sorted(NTD_VARIANTS))
def test_zero_alpha_b_is_ntd(name):
    """α_b = 0, b0 = 0: B̂ ≡ 0 and every output and state entry equals NTD's exactly."""
    policy, _, td = small_slice()
    kw = dict(gamma=GAMMA, **NTD_VARIANTS[name])
    ntd = NTDLoss(policy, td_critic((L,)), **kw)
    ext = ExtendedNTDLoss(policy, td_critic((L,)), alpha_b=0.0, lam_b=0.7, **kw)
    for k in range(3):
        o1, o2 = ntd(td[..., 10 * k : 10 * (k + 1)]), ext(td[..., 10 * k : 10 * (k + 1)])
        for key in ("npg_estimate", "td_error", "step_size", "diverged"):
            torch.testing.assert_close(o1[key], o2[key], atol=0, rtol=0)
    s1, s2 = ntd.state_dict(), ext.state_dict()
    for key, v in s1.items():
        torch.testing.assert_close(v, s2[key], atol=0, rtol=0, msg=key)
    assert (ext.b == 0).all()
    assert (o2["baseline_criterion"] == 0).all()


def hand_fig_3_9(policy, td, *, alpha_w, alpha_b, lam_w, lam_b, beta):
    """Fig. 3.9 (module docstring's reading) as a plain loop, V̂ ≡ 0 (frozen), [L, C, T] data."""
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])
    phi, phi2 = td["observation"], td["next", "observation"]
    r = td["next", "reward"].squeeze(-1)
    w = torch.zeros(L, S, dtype=DTYPE)
    b = torch.zeros(L, S, dtype=DTYPE)
    zw = torch.zeros(*psi.shape[:2], S, dtype=DTYPE)
    zb = torch.zeros_like(zw)
    crit = []
    for t in range(psi.shape[2]):
        p, f, f2 = psi[:, :, t], phi[:, :, t], phi2[:, :, t]
        w = beta * w
        fw = (p * w.unsqueeze(1)).sum(-1)
        bt, bt2 = (f * b.unsqueeze(1)).sum(-1), (f2 * b.unsqueeze(1)).sum(-1)
        delta_b = r[:, :, t] - fw - bt + GAMMA * lam_b * bt2
        delta_w = r[:, :, t] - bt - fw
        zw = GAMMA * lam_w * zw + p
        zb = GAMMA * lam_b * zb + (p * p).sum(-1, keepdim=True) * f
        b = b + alpha_b * (delta_b.unsqueeze(-1) * zb).mean(1)
        w = w + alpha_w * (delta_w.unsqueeze(-1) * zw).mean(1)
        crit.append((f * b.unsqueeze(1)).sum(-1).abs().mean(1))
    return w, b, torch.stack(crit, -1).mean(-1)


def test_recursion_and_criterion_by_hand():
    policy, _, td = small_slice(steps=12)
    kw = dict(alpha_w=0.3, alpha_b=0.2, lam_w=0.5, lam_b=0.6, beta=0.9)
    frozen = TDLambdaValueCritic(
        S, alpha_v=1.0, gamma=GAMMA, population_shape=(L,), v0=torch.zeros(L, S), frozen=True
    )
    loss = ExtendedNTDLoss(policy, frozen, gamma=GAMMA, **kw)
    out = loss(td[..., :5])
    out = loss(td[..., 5:])
    w, b, c = hand_fig_3_9(policy, td, **kw)
    torch.testing.assert_close(loss.w, w, atol=1e-12, rtol=0)
    torch.testing.assert_close(loss.b, b, atol=1e-12, rtol=0)
    torch.testing.assert_close(out["baseline_criterion"], c, atol=1e-12, rtol=0)
    torch.testing.assert_close(out["baseline_parameter"], b, atol=1e-12, rtol=0)
    assert (b.abs() > 1e-3).any()
    # a state_dict saved when the count was a float64 tensor loads into the integer count
    state = loss.state_dict()
    assert state["criterion_count"].dtype == torch.long and int(state["criterion_count"]) == 12
    state["criterion_count"] = state["criterion_count"].double()
    again = ExtendedNTDLoss(policy, frozen, gamma=GAMMA, **kw)
    again.load_state_dict(state)
    torch.testing.assert_close(again.criterion(), c, atol=1e-12, rtol=0)
    loss.reset_criterion()
    assert torch.isnan(loss.criterion()).all()


def make_ext(policy):
    kw = dict(NTD_VARIANTS["normalized"])
    return ExtendedNTDLoss(
        policy, td_critic(policy.population_shape), gamma=GAMMA, alpha_b=0.05, lam_b=0.6, **kw
    )


def test_batched_equals_stepwise():
    """Learning critic, traces λ_w, λ_b, forgetting, step normalization: one slice of T steps ==
    T slices of one step."""
    policy, _, td = small_slice()
    whole, steps = make_ext(policy), make_ext(policy)
    out = whole(td)
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
    assert_same_state(whole, steps, atol=1e-10)
    for key in ("npg_estimate", "baseline_criterion", "baseline_parameter"):
        torch.testing.assert_close(out[key], last[key], atol=1e-10, rtol=0)
    assert (whole.b.abs() > 1e-3).any()


def test_population_of_one_equals_single_learner():
    policy, _, td = small_slice()
    full = make_ext(policy)
    full(td)
    for i in range(L):
        single = SigmoidPolicy(S, theta0=policy.theta[i].detach())
        one = SigmoidPolicy(S, population_shape=(1,), theta0=policy.theta[i : i + 1].detach())
        a, b = make_ext(single), make_ext(one)
        a(td[i])
        b(td[i : i + 1])
        torch.testing.assert_close(a.w, full.w[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(a.b, full.b[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(b.b[0], a.b, atol=1e-12, rtol=0)
        torch.testing.assert_close(a.criterion(), full.criterion()[i], atol=1e-12, rtol=0)


def test_state_dict_resume_and_sgd_step():
    policy, _, td = small_slice()
    ref = make_ext(policy)
    ref(td)
    first = make_ext(policy)
    first(td[..., :13])
    resumed = make_ext(policy)
    resumed.load_state_dict(first.state_dict())
    out = resumed(td[..., 13:])
    assert_same_state(ref, resumed)
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["npg_estimate"], atol=0, rtol=0)


def three_state_setup(n_learners: int, steps: int, seed: int):
    """Held policy θ = (0, 0.3) on ``three_state()``: π(A1|s) = (.51, .57, .95), so ‖ψ‖² depends
    on the action (at θ = 0 it does not, and B ≡ V − V̂ carries no variance information). V̂ is
    frozen at the TD(0) fixed point with the given features (the limit of NTD's own critic), so
    the two algorithms differ only by B̂."""
    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.envs.generators import three_state
    from torchrl_nsg.exact import expected_reward, policy_chain, stationary_distribution

    mdp = three_state()
    phi = mdp.features
    policy = SigmoidPolicy(
        2, population_shape=(n_learners,), theta0=torch.tensor([0.0, 0.3], dtype=DTYPE)
    )
    with torch.no_grad():
        pi = policy.table(phi)[0][0]
    P_pi = policy_chain(mdp.P, pi)
    d = stationary_distribution(P_pi)
    r_pi = (pi * expected_reward(mdp.P, mdp.R)).sum(-1)
    A = phi.T @ (d[:, None] * (phi - THREE_GAMMA * P_pi @ phi))
    v = torch.linalg.solve(A, phi.T @ (d * r_pi))
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[n_learners, 1], seed=seed + 100)
    torch.manual_seed(seed)
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)

    def critic():
        return TDLambdaValueCritic(
            2, alpha_v=1.0, gamma=THREE_GAMMA, population_shape=(n_learners,), v0=v, frozen=True
        )

    return policy, td, critic


THREE_GAMMA = 0.9


def test_extended_ntd_lowers_variance_on_three_state_mdp():
    """Across 500 learners (same trajectories for both algorithms), the total variance of ŵ over
    the second half of a 6000-step run is lower with extended NTD.

    Steps: α_w = 0.005; α_b = 3e-5 (the largest single-sample gain α_b‖ψ‖²‖φ‖² is then
    3e-5 · 92 · 101 ≈ 0.28). Explored on this setup: α_b = 5e-4 diverges, 1e-4 makes b so noisy
    that extended NTD's variance is 1.8x NTD's, 5e-5 gives 0.94 after 4000 steps. With the optimal
    b* of the ‖ψ‖²-weighted fit and ŵ at its limit, the per-step variance of Δŵ (eq 3.14's
    argument) would drop to 0.64 of NTD's (computed exactly); b learned from 0 gets part of the way
    (it learns B̂(S3) first; its constant direction is slow with these features). Observed
    variance ratios on seeds 1-4: 0.832, 0.830, 0.827, 0.841 (each 500-learner variance has ~6%
    relative sampling error, the ratio less: both runs share the trajectories). Asserted: < 0.92.
    """
    n, steps = 500, 6000
    policy, td, critic = three_state_setup(n, steps, seed=1)
    kw = dict(gamma=THREE_GAMMA, alpha_w=0.005)
    ntd = NTDLoss(policy, critic(), **kw)
    ext = ExtendedNTDLoss(policy, critic(), alpha_b=3e-5, **kw)
    var_ntd, var_ext = 0.0, 0.0
    chunk = steps // 10
    for k in range(10):
        part = td[..., k * chunk : (k + 1) * chunk]
        w1, w2 = ntd(part)["npg_estimate"], ext(part)["npg_estimate"]
        if k >= 5:
            var_ntd += w1.var(0).sum().item()
            var_ext += w2.var(0).sum().item()
    ratio = var_ext / var_ntd
    assert ratio < 0.92, ratio
    assert torch.isfinite(ext.b).all()
    # B̂ learned the S3 part of B (B*(S3) = 0.42 for the weighted fit): ĉ(π) is clearly positive
    assert ext.criterion().mean().item() > 0.05


def test_driven_by_collector():
    """``Collector`` on the three-state MDP (one learner, 16 chains, policy held fixed): batches
    fed one by one == their concatenation; ĉ(π) is finite and positive."""

    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.envs.generators import three_state

    mdp = three_state()
    policy = SigmoidPolicy(2, theta0=torch.tensor([0.0, 0.3], dtype=DTYPE))
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[16], seed=3)
    chains, steps, batches = 16, 50, 4

    def make():
        return ExtendedNTDLoss(
            policy, gamma=THREE_GAMMA, alpha_w=0.005, alpha_v=0.002, alpha_b=3e-5, lam_b=0.3
        )

    loss, out, whole, _ = drive_by_collector(
        env,
        policy,
        make,
        chains=chains,
        steps=steps,
        batches=batches,
    )
    assert_same_state(loss, whole, atol=1e-10)
    assert torch.isfinite(out["npg_estimate"]).all()
    assert out["baseline_criterion"].item() > 0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(alpha_b=-1e-3), "alpha_b"),
        (dict(alpha_b=float("inf")), "alpha_b"),
        (dict(lam_b=1.5), "lam_b"),
        (dict(lam_b=-0.1), "lam_b"),
        (dict(iota=0.1), "iota"),
        (dict(iota="x"), "iota"),
        (dict(estimator="least_squares"), "estimator"),
        (dict(b0=torch.zeros(5)), "b0"),
        (dict(b0=torch.full((S,), float("nan"))), "b0"),
        (dict(gamma=1.0), "gamma"),
        (dict(lam_w=2.0), "lam_w"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=f"^{field}:"):
        ExtendedNTDLoss(policy, **kwargs)


def test_update_false_changes_nothing():
    policy, _, td = small_slice()
    loss = make_ext(policy)
    loss(td[..., :10])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    out = loss(td[..., 10:], update=False)
    for k, v in loss.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    torch.testing.assert_close(out["baseline_parameter"], loss.b)
    out = loss(TensorDict({}, batch_size=[]), update=False)
    with pytest.raises(ValueError, match=r"^tensordict"):
        loss(TensorDict({}, batch_size=[]))


def test_fault_is_contained_to_one_learner():
    """A non-finite reward in learner 1's data spoils only learner 1's ŵ and b (reported, zero
    actor step)."""
    policy, _, td = small_slice(steps=10)
    ref = make_ext(policy)
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make_ext(policy)
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(loss.w[[0, 2]], ref.w[[0, 2]], atol=0, rtol=0)
    torch.testing.assert_close(loss.b[[0, 2]], ref.b[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert (policy.theta.grad[1] == 0).all()
    assert torch.isfinite(policy.theta.grad).all()
