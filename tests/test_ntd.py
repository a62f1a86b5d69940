"""NTD (Table 3.1, Algorithm 2) against the exact Kakade NPG of the discounted gradient.

Exact targets, for a fixed policy with one-hot features (F̄_a diagonal, positive definite):

* with the exact V_γ (critic frozen at ``discounted(...)["value"]``), both estimators converge to
  w* = F̄_a⁻¹ ∇^γR, ∇^γR = ``discounted(...)["biased_gradient"]`` (eq 2.10, Theorem 1);
* with a wrong V̂ = V_γ + c and λ_w = 0 the regression of δ̂ = r + γV̂(s') − V̂(s) on ψ converges
  to F̄_a⁻¹ Σ dπψ (r̄ + γ Σ_s' p V̂(s')) (the V̂(s) term drops out since Σ_a πψ = 0): biased by
  O(|c|);
* with λ_w = 1 the same wrong V̂ gives w* again (Theorem 2).

Population: 3 learners, each its own random 4-state MDP and policy (see
``test_value_critic.population_rollout``), 256 chains × 2000 steps per learner.
"""

from __future__ import annotations

import pytest
import torch
from stream_helpers import drive_by_collector, small_slice
from tensordict import TensorDict
from test_value_critic import DTYPE, GAMMA, L, N, S, T, assert_same_state, population_rollout

from torchrl_nsg.exact import analyze, expected_reward
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives import NTDLoss

#: the deliberately wrong value offset of the Theorem 2 tests
OFFSET = torch.tensor([1.0, -1.0, 2.0, 0.0], dtype=DTYPE)


def exact_targets(policy, P, R, exact):
    """``(w*, biased λ_w=0 limit for V̂ = V_γ + OFFSET)``, both ``[L, S]``."""
    feats = torch.eye(S, dtype=DTYPE)
    with torch.no_grad():
        pi, score = policy.table(feats)
    an = analyze(P, R, pi, score, natural=())
    Fa = an["fisher_action"]
    assert bool((torch.linalg.cond(Fa) < 1e3).all())
    w_star = torch.linalg.solve(Fa, exact["biased_gradient"])
    v_hat = exact["value"] + OFFSET
    q_hat = expected_reward(P, R) + GAMMA * torch.einsum("lsat,lt->lsa", P, v_hat)
    g_hat = torch.einsum("ls,lsa,lsan,lsa->ln", an["stationary"], pi, score, q_hat)
    return w_star, torch.linalg.solve(Fa, g_hat)


@pytest.fixture(scope="module")
def data():
    from test_value_critic import dirichlet_mdps

    policy, exact, td = population_rollout(0, N, T)
    P, R = dirichlet_mdps(L, S, 0)
    w_star, w_biased = exact_targets(policy, P, R, exact)
    return policy, exact, td, w_star, w_biased


def frozen_critic(v: torch.Tensor) -> TDLambdaValueCritic:
    return TDLambdaValueCritic(
        S, alpha_v=1.0, gamma=GAMMA, population_shape=(L,), v0=v, frozen=True
    )


def run(policy, critic, td, chunks: int = 4, **kwargs) -> list[torch.Tensor]:
    loss = NTDLoss(policy, critic, gamma=GAMMA, **kwargs)
    step = td.batch_size[-1] // chunks
    return [loss(td[..., k * step : (k + 1) * step])["npg_estimate"] for k in range(chunks)]


# Observed over 5 seeds (3 learners each, |w*| ≤ 2.5, max-norm error after 512k transitions per
# learner; the 4 numbers per run are after each quarter): least squares with the exact V ≤ 0.013
# (0.024 → 0.010 on seed 0: error ∝ 1/√n), gradient descent with a constant α_w = 0.5 ≤ 0.094 (a
# noise floor ∝ √(α_w/N), reached within the first quarter); with the wrong V̂: λ_w = 0 to the
# biased limit LS ≤ 0.031, gradient ≤ 0.136; λ_w = 1 to w* LS ≤ 0.046, gradient ≤ 0.19 (the
# trace carries γ-discounted past scores: more variance). The biases to be detected are
# 0.97-1.67. Tolerances ~2x the worst observed.
TOL = {
    ("least_squares", "exact"): 0.03,
    ("gradient", "exact"): 0.18,
    ("least_squares", "wrong"): 0.1,
    ("gradient", "wrong"): 0.4,
}
ALPHA_W = 0.5


@pytest.mark.parametrize("estimator", ["gradient", "least_squares"])
def test_exact_value_gives_kakade_npg(data, estimator):
    policy, exact, td, w_star, _ = data
    ws = run(policy, frozen_critic(exact["value"]), td, estimator=estimator, alpha_w=ALPHA_W)
    errs = [(w - w_star).abs().max().item() for w in ws]
    assert errs[-1] < TOL[estimator, "exact"], errs


@pytest.mark.parametrize("estimator", ["gradient", "least_squares"])
def test_theorem2_lambda_one_removes_value_bias(data, estimator):
    """Wrong V̂: λ_w = 0 converges to the exact biased limit, λ_w = 1 to w* (Theorem 2)."""
    policy, exact, td, w_star, w_biased = data
    v_hat = exact["value"] + OFFSET
    bias = (w_biased - w_star).abs().max().item()
    assert bias > 0.9  # the test can tell the two limits apart
    tol = TOL[estimator, "wrong"]
    w0 = run(policy, frozen_critic(v_hat), td, estimator=estimator, lam_w=0.0, alpha_w=ALPHA_W)
    w1 = run(policy, frozen_critic(v_hat), td, estimator=estimator, lam_w=1.0, alpha_w=ALPHA_W)
    err0_biased = (w0[-1] - w_biased).abs().max().item()
    err0 = (w0[-1] - w_star).abs().max().item()
    err1 = (w1[-1] - w_star).abs().max().item()
    assert err0_biased < tol, err0_biased
    assert err1 < tol, err1
    assert err0 > 0.8 * bias, (err0, bias)


def test_learned_critic_gives_kakade_npg(data):
    """End to end: NTD with its own LSTD(0) critic (solved per step) and least squares."""
    policy, exact, td, w_star, _ = data
    critic = LSTDLambdaValueCritic(S, gamma=GAMMA, population_shape=(L,), solve="step")
    short = td[..., :500]
    loss = NTDLoss(policy, critic, gamma=GAMMA, lam_w=1.0, estimator="least_squares")
    w = loss(short)["npg_estimate"]
    # LSTD(0)'s V is only estimated; λ_w = 1 makes ŵ insensitive to its error. 128k transitions
    # per learner; observed over 5 seeds: ŵ error ≤ 0.038, V error ≤ 0.034.
    assert (w - w_star).abs().max().item() < 0.08
    assert (critic.v - exact["value"]).abs().max().item() < 0.07


VARIANTS = {
    "gradient": dict(estimator="gradient", lam_w=0.6, beta=0.9, iota=0.3, alpha_w=0.2),
    "gradient_normalized": dict(
        estimator="gradient",
        lam_w=0.6,
        beta=0.95,
        iota=0.2,
        alpha_w=0.1,
        normalize_step=True,
        norm_forgetting=0.9,
    ),
    "least_squares": dict(estimator="least_squares", lam_w=0.6, beta=0.95, iota=0.3),
}


def make_loss(policy, name: str, lstd: bool = False) -> NTDLoss:
    pop = policy.population_shape
    if lstd:
        critic = LSTDLambdaValueCritic(S, gamma=GAMMA, lam=0.5, population_shape=pop, solve="step")
    else:
        critic = TDLambdaValueCritic(S, alpha_v=0.2, gamma=GAMMA, lam=0.5, population_shape=pop)
    return NTDLoss(policy, critic, gamma=GAMMA, **VARIANTS[name])


@pytest.mark.parametrize("lstd", [False, True])
@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_batched_equals_stepwise(name, lstd):
    """A learning critic, ι ≠ 0, forgetting and traces: one slice of T steps == T slices of 1."""
    policy, _, td = small_slice()
    whole, steps = make_loss(policy, name, lstd), make_loss(policy, name, lstd)
    out = whole(td)
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
    assert_same_state(whole, steps)
    torch.testing.assert_close(out["npg_estimate"], last["npg_estimate"], atol=1e-12, rtol=0)
    assert torch.isfinite(out["npg_estimate"]).all()


def test_iota_terms_enter_one_step_late():
    """ι-terms wait for ψ_{t+1}: after a three-step slice, ŵ equals a per-step loop that knows
    ψ_{t+1} (written out by hand), except for the last step's ι-term, still pending."""
    policy, _, td = small_slice(steps=3)
    iota, beta, alpha, gl = 0.4, 0.9, 0.3, GAMMA * 0.5
    loss = NTDLoss(
        policy,
        frozen_critic(torch.zeros(L, S, dtype=DTYPE)),
        gamma=GAMMA,
        lam_w=0.5,
        beta=beta,
        iota=iota,
        alpha_w=alpha,
    )
    loss(td)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])  # [L, 3, 2, S]
    r = td["next", "reward"].squeeze(-1)
    w, z = torch.zeros(L, S, dtype=DTYPE), torch.zeros(L, 3, S, dtype=DTYPE)
    psi_next = [psi[..., 1, :], psi[..., 2, :], None]
    for t in range(3):
        w = beta * w
        ahead = 0.0 if psi_next[t] is None else iota * (psi_next[t] * w.unsqueeze(1)).sum(-1)
        dw = r[..., t] - (psi[..., t, :] * w.unsqueeze(1)).sum(-1) + ahead
        z = gl * z + psi[..., t, :]
        w = w + alpha * (dw.unsqueeze(-1) * z).mean(1)
    torch.testing.assert_close(loss.w, w, atol=1e-12, rtol=0)
    assert (loss.pending.abs() > 0).any()  # step 2's ι-term awaits ψ_3


def test_population_of_one_equals_single_learner():
    policy, _, td = small_slice()
    for i in range(L):
        single = SigmoidPolicy(S, theta0=policy.theta[i].detach())
        one = SigmoidPolicy(S, population_shape=(1,), theta0=policy.theta[i : i + 1].detach())
        full = make_loss(policy, "gradient")
        a, b = make_loss(single, "gradient"), make_loss(one, "gradient")
        full(td)
        a(td[i])
        b(td[i : i + 1])
        torch.testing.assert_close(a.w, full.w[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(b.w[0], a.w, atol=1e-12, rtol=0)


def test_loss_gradient_is_minus_estimate_and_sgd_step():
    policy, _, td = small_slice()
    loss = make_loss(policy, "least_squares")
    out = loss(td)
    theta0 = policy.theta.detach().clone()
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)
    opt.zero_grad()
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["npg_estimate"], atol=0, rtol=0)
    opt.step()
    torch.testing.assert_close(policy.theta.detach(), theta0 + 0.05 * out["npg_estimate"])
    torch.testing.assert_close(out["npg_norm"], out["npg_estimate"].norm(dim=-1))
    assert out["td_error"].shape == (L,)


def test_update_false_changes_nothing():
    policy, _, td = small_slice()
    loss = make_loss(policy, "gradient")
    loss(td[..., :10])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    out = loss(td[..., 10:], update=False)
    for k, v in loss.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    assert torch.isnan(out["td_error"]).all()
    out = loss(TensorDict({}, batch_size=[]), update=False)  # no data needed
    torch.testing.assert_close(out["npg_estimate"], loss.w)


def test_step_size_normalization():
    """α_w = α̃_w / mean‖ψ‖ over all steps so far (ρ = 1), averaged over chains."""
    policy, _, td = small_slice(steps=12)
    crit = frozen_critic(torch.zeros(L, S, dtype=DTYPE))
    loss = NTDLoss(policy, crit, gamma=GAMMA, alpha_w=0.1, normalize_step=True)
    out = loss(td)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])
    ref = 0.1 / psi.norm(dim=-1).mean((1, 2))
    torch.testing.assert_close(out["step_size"], ref, atol=1e-12, rtol=0)


def test_state_dict_resume():
    policy, _, td = small_slice()
    ref = make_loss(policy, "gradient")
    ref(td)
    first = make_loss(policy, "gradient")
    first(td[..., :13])
    resumed = make_loss(policy, "gradient")
    resumed.load_state_dict(first.state_dict())
    resumed(td[..., 13:])
    assert_same_state(ref, resumed)


def test_driven_by_collector():
    """``torchrl.collectors.Collector`` on ``FiniteMDPEnv`` (one learner, 64 chains): the
    consecutive batches continue the chains, so feeding them one by one equals feeding their
    concatenation, and the least-squares estimate converges to w*."""
    from test_value_critic import dirichlet_mdps

    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.exact import discounted

    P, R = dirichlet_mdps(1, S, 7)
    P, R = P[0], R[0]
    feats = torch.eye(S, dtype=DTYPE)
    theta = torch.tensor([0.5, -1.0, 0.3, 1.2], dtype=DTYPE)
    policy = SigmoidPolicy(S, theta0=theta)
    with torch.no_grad():
        pi, score = policy.table(feats)
    exact = discounted(P, R, pi, score, GAMMA)
    w_star = torch.linalg.solve(
        analyze(P, R, pi, score, natural=())["fisher_action"], exact["biased_gradient"]
    )
    env = FiniteMDPEnv(P, R, feats, batch_size=[64], seed=123)
    chains, steps, batches = 64, 250, 8

    def critic():
        return TDLambdaValueCritic(S, alpha_v=1.0, gamma=GAMMA, v0=exact["value"], frozen=True)

    loss, out, whole, _ = drive_by_collector(
        env,
        policy,
        lambda: NTDLoss(policy, critic(), gamma=GAMMA, estimator="least_squares"),
        chains=chains,
        steps=steps,
        batches=batches,
    )
    assert_same_state(loss, whole)
    # 128k transitions, a quarter of the population tests' 512k: the least-squares tolerance
    # scaled by √4 = 2 (observed 0.017)
    err = (out["npg_estimate"] - w_star).abs().max().item()
    assert err < 2 * TOL["least_squares", "exact"], err


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(estimator="newton"), "estimator"),
        (dict(gamma=1.0), "gamma"),
        (dict(lam_w=1.2), "lam_w"),
        (dict(lam_w=-0.1), "lam_w"),
        (dict(beta=1.5), "beta"),
        (dict(beta=-0.5), "beta"),
        (dict(iota=float("nan")), "iota"),
        (dict(iota="x"), "iota"),
        (dict(alpha_w=0.0), "alpha_w"),
        (dict(ridge=-1e-3), "ridge"),
        (dict(norm_forgetting=0.0), "norm_forgetting"),
        (dict(alpha_v=0.0), "alpha_v"),
        (dict(lam_v=2.0), "lam_v"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=f"^{field}"):
        NTDLoss(policy, **kwargs)


def test_bad_critics():
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=r"^value_critic: population"):
        NTDLoss(policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.9), gamma=0.9)
    with pytest.raises(ValueError, match=r"^value_critic: gamma"):
        NTDLoss(
            policy,
            TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.5, population_shape=(L,)),
            gamma=0.9,
        )
    with pytest.raises(ValueError, match=r"^actor_network"):
        NTDLoss(torch.nn.Linear(2, 2), gamma=0.9)


def test_set_keys():
    """Renamed entries via ``set_keys`` give the same estimate as the default keys."""
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy, "gradient")
    ref(td)
    renamed = td.rename_key_("observation", "phi").rename_key_(("next", "observation"), "phi2")
    loss = make_loss(policy, "gradient")
    loss.set_keys(observation="phi", next_observation="phi2")
    loss(renamed)
    torch.testing.assert_close(loss.w, ref.w, atol=0, rtol=0)
    with pytest.raises(ValueError):
        loss.set_keys(nonsense="x")


def test_fault_is_contained_to_one_learner():
    """A non-finite reward in learner 1's data spoils only learner 1 (reported, zero step)."""
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy, "gradient")
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make_loss(policy, "gradient")
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(loss.w[[0, 2]], ref.w[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


def test_actor_critic_learns_with_collector_and_train_online():
    """Table 3.1 end to end (actor update θ := θ + α_θ ŵ through SGD) on Kakade's two-state
    MDP, driven by ``Collector`` and ``train_online``: the collector sees the updated θ (same
    module, no copy) and the average reward rises from R(θ0) = 0.69 (observed: 0.9996 after 40
    updates of 160 transitions; R = 1 is the self-loop on s1, the near plateau of fig 3.2)."""
    from torchrl.collectors import Collector

    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.envs.generators import kakade_two_state
    from torchrl_nsg.exact import average_reward
    from torchrl_nsg.training import train_online

    mdp = kakade_two_state()
    policy = SigmoidPolicy(mdp.n_features, theta0=mdp.theta0)

    def reward() -> float:
        with torch.no_grad():
            return average_reward(mdp.P, mdp.R, policy.table(mdp.features)[0]).item()

    r0 = reward()
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[16], seed=5)
    collector = Collector(
        env, policy, frames_per_batch=160, total_frames=-1, auto_register_policy_transforms=False
    )
    loss = NTDLoss(policy, gamma=0.9, alpha_w=0.1, alpha_v=0.05, beta=0.99)
    opt = torch.optim.SGD(policy.parameters(), lr=0.5)
    try:
        out = train_online(loss, opt, steps=40, data=collector, record=("npg_norm",))
    finally:
        collector.shutdown()
    assert out["npg_norm"].shape == (40,)
    assert abs(r0 - 0.6936) < 1e-3
    assert reward() > r0 + 0.25
