"""GPOMDP (Baxter & Bartlett 2001) against the exact biased gradient ∇^βR (eq 2.10).

Exact targets, for a fixed policy: Δ → ∇^βR = ``discounted(..., gamma=β)["biased_gradient"]``
with or without the TD-error value baseline (it is unbiased for any V when the critic discounts
with β, see :mod:`torchrl_nsg.objectives.gpomdp`), and ∇^βR → ∇R as β → 1 (Lemma 1).

Data: the population of ``test_value_critic.population_rollout`` (3 learners, each its own
random 4-state MDP and policy, 256 chains × 2000 steps = 512k transitions per learner); for the
variance test 32 replicas of one learner (same MDP and θ, 8 chains × 500 steps each) with every
reward shifted by +3 (which leaves ∇^βR unchanged, Σ_a πψ = 0, and shows what a baseline is for).
"""

from __future__ import annotations

import itertools

import pytest
import torch
from stream_helpers import drive_by_collector, small_slice
from tensordict import TensorDict
from test_value_critic import DTYPE, L, S, assert_same_state, dirichlet_mdps, population_rollout

from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.exact import analyze, discounted
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives._exact_reference import angle_degrees
from torchrl_nsg.objectives.gpomdp import GPOMDPLoss

FEATS = torch.eye(S, dtype=DTYPE)


@pytest.fixture(scope="module")
def data():
    """``(policy, P, R, td)`` of the 3-learner population, 256 × 2000 transitions each."""
    policy, _, td = population_rollout(0, 256, 2000)
    P, R = dirichlet_mdps(L, S, 0)
    return policy, P, R, td


def tables(policy):
    with torch.no_grad():
        return policy.table(FEATS)


def exact_value_critic(v: torch.Tensor, beta: float) -> TDLambdaValueCritic:
    pop = v.shape[:-1]
    return TDLambdaValueCritic(S, alpha_v=1.0, gamma=beta, population_shape=pop, v0=v, frozen=True)


# Observed over 5 seeds (3 learners each; |∇^βR| ≤ 0.13; max-norm error after 512k transitions
# per learner): β = 0.5: no baseline ≤ 0.0016, LSTD(0) baseline ≤ 0.0007; β = 0.9: no baseline
# ≤ 0.0047, LSTD(0) ≤ 0.0022 (the error ∝ 1/√((1 − β)n)). Tolerances ~2x the worst observed;
# the bias ∇R − ∇^βR the test must not confuse with noise is 0.048 here at β = 0.5 (asserted
# > 3x the tolerance).
TOL = {0.5: 0.0035, 0.9: 0.01}


@pytest.mark.parametrize("baseline", [None, "value"])
@pytest.mark.parametrize("beta", [0.5, 0.9])
def test_converges_to_biased_gradient(data, beta, baseline):
    policy, P, R, td = data
    pi, score = tables(policy)
    target = discounted(P, R, pi, score, beta)["biased_gradient"]
    grad = analyze(P, R, pi, score, natural=())["policy_gradient"]
    loss = GPOMDPLoss(policy, gamma=beta, baseline=baseline)
    loss.set_exact_reference(P, R, FEATS)
    out = loss(td)
    err = (out["gradient_estimate"] - target).abs().max().item()
    assert err < TOL[beta], err
    if beta == 0.5:
        assert (grad - target).abs().max().item() > 3 * TOL[beta]
    # the reported angle is to the exact ∇R; with 512k transitions it is the exact angle between
    # ∇^βR and ∇R up to a few degrees (|∇^βR| ≥ 0.05: an error of 0.01 turns it by ≤ ~11°,
    # observed ≤ 2.2°, at β = 0.9 without a baseline)
    exact_angle = angle_degrees(target, grad)
    assert (out["angle_to_exact"] - exact_angle).abs().max().item() < 5.0


def test_biased_gradient_tends_to_exact_gradient_as_beta_to_one(data):
    """The exact side of "β → 1": the angle between ∇^βR and ∇R shrinks (Lemma 1, ε = O(1 − β)),
    and GPOMDP's estimate follows (β = 0.5 vs 0.9, mean over the 3 learners; exact angles
    10.5° vs 2.2° mean here, estimated 10.2° vs 3.3° from 256k transitions per learner)."""
    policy, P, R, td = data
    pi, score = tables(policy)
    grad = analyze(P, R, pi, score, natural=())["policy_gradient"]
    angles = [
        angle_degrees(discounted(P, R, pi, score, b)["biased_gradient"], grad).mean().item()
        for b in (0.5, 0.9, 0.99, 0.999)
    ]
    assert all(a > b for a, b in itertools.pairwise(angles)), angles
    assert angles[-1] < 0.1, angles
    est = []
    for beta in (0.5, 0.9):
        loss = GPOMDPLoss(policy, gamma=beta)
        loss.set_exact_reference(P, R, FEATS)
        est.append(loss(td[..., :1000])["angle_to_exact"].mean().item())
    assert est[1] < est[0] - 4.0, est


def replica_rollout(seed: int, K: int, n_chains: int, steps: int, offset: float):
    """K replicas of one learner (same MDP, same θ): ``(policy [K], P, R, td [K, N, T])``."""
    P, R = dirichlet_mdps(1, S, seed)
    P, R = P[0], R[0] + offset
    g = torch.Generator().manual_seed(seed + 1)
    theta = torch.randn(S, generator=g, dtype=DTYPE)
    policy = SigmoidPolicy(S, population_shape=(K,), theta0=theta.expand(K, S))
    shape = (K, n_chains, S, 2, S)
    env = FiniteMDPEnv(
        P.expand(shape), R.expand(shape), FEATS, batch_size=[K, n_chains], seed=seed + 1000
    )
    torch.manual_seed(seed)
    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    return policy, P, R, td


def test_value_baseline_same_limit_lower_variance():
    """32 replicas: the spread of Δ across replicas (its standard error) falls ~10x with the
    LSTD(0) baseline (observed over 5 seeds: std ratio 0.07–0.10 for the learned and the exact
    V_β), and the replica means agree with ∇^βR within 4 standard errors of the mean, both with
    and without the baseline (observed over 5 seeds: ≤ 2.4 standard errors)."""
    K, beta = 32, 0.8
    policy, P, R, td = replica_rollout(0, K, 8, 500, offset=3.0)
    pi, score = tables(policy)
    ex = discounted(P, R, pi[0], score[0], beta)
    plain = GPOMDPLoss(policy, gamma=beta, baseline=None)(td)["gradient_estimate"]
    learned = GPOMDPLoss(policy, gamma=beta)(td)["gradient_estimate"]
    exact_v = GPOMDPLoss(policy, exact_value_critic(ex["value"].expand(K, S), beta), gamma=beta)
    exact_v = exact_v(td)["gradient_estimate"]
    std = {}
    for name, est in (("plain", plain), ("learned", learned), ("exact_v", exact_v)):
        std[name] = est.std(0)
        sem = std[name] / K**0.5
        z = ((est.mean(0) - ex["biased_gradient"]).abs() / sem).max().item()
        assert z < 4.0, (name, z)
    assert (std["learned"] < 0.3 * std["plain"]).all(), std
    assert (std["exact_v"] < 0.3 * std["plain"]).all(), std


def test_online_recursion_by_hand():
    """Three steps of z := βz + ψ, Δ := Δ + (zδ − Δ)/n by hand (ρ = 0.7, a frozen V̂)."""
    policy, _, td = population_rollout(5, 3, 3)
    beta, rho = 0.6, 0.7
    v = torch.randn(L, S, dtype=DTYPE)
    loss = GPOMDPLoss(policy, exact_value_critic(v, beta), gamma=beta, mean_forgetting=rho)
    loss(td)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])  # [L, 3, T, S]
    vs = torch.gather(v.unsqueeze(1).expand(L, 3, S), 2, td["state"])
    vn = torch.gather(v.unsqueeze(1).expand(L, 3, S), 2, td["next", "state"])
    delta = td["next", "reward"].squeeze(-1) + beta * vn - vs
    z, est, n = torch.zeros(L, 3, S, dtype=DTYPE), torch.zeros(L, S, dtype=DTYPE), 0.0
    for t in range(3):
        z = beta * z + psi[..., t, :]
        n = rho * n + 1
        est = est + ((z * delta[..., t, None]).mean(1) - est) / n
    torch.testing.assert_close(loss.estimate, est, atol=1e-12, rtol=0)


VARIANTS = {
    "plain": dict(baseline=None, gamma=0.7, mean_forgetting=0.95),
    "lstd_step": dict(gamma=0.7, mean_forgetting=0.9),
    "lstd_update": dict(gamma=0.7),
}


def make_loss(policy, name: str) -> GPOMDPLoss:
    kwargs = dict(VARIANTS[name])
    if name == "lstd_update":
        pop = policy.population_shape
        critic = LSTDLambdaValueCritic(S, gamma=0.7, beta=0.9, population_shape=pop)
        return GPOMDPLoss(policy, critic, **kwargs)
    return GPOMDPLoss(policy, **kwargs)


@pytest.mark.parametrize("name", ["plain", "lstd_step"])
def test_batched_equals_stepwise(name):
    """Traces, forgetting and a learning LSTD(0) critic: one slice of T steps == T slices of 1."""
    policy, _, td = small_slice()
    whole, steps = make_loss(policy, name), make_loss(policy, name)
    out = whole(td)
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
    assert_same_state(whole, steps, atol=1e-12)
    torch.testing.assert_close(
        out["gradient_estimate"], last["gradient_estimate"], atol=1e-12, rtol=0
    )
    assert torch.isfinite(out["gradient_estimate"]).all()


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_population_of_one_equals_single_learner(name):
    policy, _, td = small_slice()
    full = make_loss(policy, name)
    full(td)
    for i in range(L):
        single = SigmoidPolicy(S, theta0=policy.theta[i].detach())
        one = SigmoidPolicy(S, population_shape=(1,), theta0=policy.theta[i : i + 1].detach())
        a, b = make_loss(single, name), make_loss(one, name)
        a(td[i])
        b(td[i : i + 1])
        torch.testing.assert_close(a.estimate, full.estimate[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(b.estimate[0], a.estimate, atol=1e-12, rtol=0)


def test_loss_gradient_is_minus_estimate_and_sgd_step():
    policy, _, td = small_slice()
    P, R = dirichlet_mdps(L, S, 5)  # population_rollout(5, ...)'s MDPs
    loss = make_loss(policy, "lstd_step")
    loss.set_exact_reference(P, R, FEATS)
    out = loss(td)
    theta0 = policy.theta.detach().clone()
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)
    opt.zero_grad()
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["gradient_estimate"], atol=0, rtol=0)
    opt.step()
    torch.testing.assert_close(policy.theta.detach(), theta0 + 0.05 * out["gradient_estimate"])
    torch.testing.assert_close(out["gradient_norm"], out["gradient_estimate"].norm(dim=-1))
    # the angle is evaluated at the current θ (the reference follows the actor)
    pi, score = tables(policy)
    grad = analyze(P, R, pi, score, natural=())["policy_gradient"]
    again = loss(td, update=False)
    torch.testing.assert_close(again["exact_gradient"], grad, atol=0, rtol=0)
    torch.testing.assert_close(
        again["angle_to_exact"], angle_degrees(out["gradient_estimate"], grad)
    )
    loss.clear_exact_reference()
    assert "angle_to_exact" not in loss(td, update=False).keys()


def test_update_false_changes_nothing():
    policy, _, td = small_slice()
    loss = make_loss(policy, "lstd_step")
    loss(td[..., :10])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    loss(td[..., 10:], update=False)
    for k, v in loss.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    out = loss(TensorDict({}, batch_size=[]), update=False)
    torch.testing.assert_close(out["gradient_estimate"], loss.estimate)


def test_state_dict_resume():
    policy, _, td = small_slice()
    ref = make_loss(policy, "lstd_step")
    ref(td)
    first = make_loss(policy, "lstd_step")
    first(td[..., :13])
    resumed = make_loss(policy, "lstd_step")
    resumed.load_state_dict(first.state_dict())
    resumed(td[..., 13:])
    assert_same_state(ref, resumed)


def test_set_keys():
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy, "plain")
    ref(td)
    renamed = td.clone().rename_key_("observation", "phi").rename_key_(("next", "reward"), "r")
    loss = make_loss(policy, "plain")
    loss.set_keys(observation="phi", reward="r")
    loss(renamed)
    torch.testing.assert_close(loss.estimate, ref.estimate, atol=0, rtol=0)
    with pytest.raises(ValueError):
        loss.set_keys(nonsense="x")


def test_fault_is_contained_to_one_learner():
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy, "lstd_step")
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make_loss(policy, "lstd_step")
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(loss.estimate[[0, 2]], ref.estimate[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


def test_driven_by_collector():
    """``torchrl.collectors.Collector`` on ``FiniteMDPEnv`` (one learner, 64 chains, 8 batches
    of 250 steps): feeding the batches one by one equals feeding their concatenation, and Δ
    converges to ∇^βR (128k transitions, a quarter of the population test's: its β = 0.5
    tolerance scaled by √4 = 2; observed 0.0008)."""

    P, R = dirichlet_mdps(1, S, 7)
    P, R = P[0], R[0]
    beta = 0.5
    policy = SigmoidPolicy(S, theta0=torch.tensor([0.5, -1.0, 0.3, 1.2], dtype=DTYPE))
    pi, score = tables(policy)
    target = discounted(P, R, pi, score, beta)["biased_gradient"]
    env = FiniteMDPEnv(P, R, FEATS, batch_size=[64], seed=123)
    chains, steps, batches = 64, 250, 8
    loss, out, whole, _ = drive_by_collector(
        env,
        policy,
        lambda: GPOMDPLoss(policy, gamma=beta),
        chains=chains,
        steps=steps,
        batches=batches,
    )
    assert_same_state(loss, whole)
    err = (out["gradient_estimate"] - target).abs().max().item()
    assert err < 2 * TOL[beta], err


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(gamma=1.5), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(gamma=1.0), "gamma"),  # a value baseline needs the critic's trace γ < 1
        (dict(baseline="advantage"), "baseline"),
        (dict(mean_forgetting=0.0), "mean_forgetting"),
        (dict(mean_forgetting=1.2), "mean_forgetting"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=f"^{field}"):
        GPOMDPLoss(policy, **kwargs)


def test_bad_critics_and_references():
    policy = SigmoidPolicy(S, population_shape=(L,))
    GPOMDPLoss(policy, gamma=1.0, baseline=None)  # β = 1 is fine without a baseline
    with pytest.raises(ValueError, match=r"^value_critic: population"):
        GPOMDPLoss(policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.9), gamma=0.9)
    with pytest.raises(ValueError, match=r"^value_critic: gamma"):
        GPOMDPLoss(
            policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.5, population_shape=(L,)), gamma=0.9
        )
    with pytest.raises(ValueError, match=r"^value_critic: must be None"):
        GPOMDPLoss(policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.9), baseline=None)
    with pytest.raises(ValueError, match=r"^actor_network"):
        GPOMDPLoss(torch.nn.Linear(2, 2))
    loss = GPOMDPLoss(policy)
    P, R = dirichlet_mdps(L, S, 0)
    with pytest.raises(ValueError, match=r"^features"):
        loss.set_exact_reference(P, R, torch.eye(S + 1, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^R"):
        loss.set_exact_reference(P, R[..., :2], FEATS)
    with pytest.raises(ValueError, match=r"^P"):
        loss.set_exact_reference(P[..., :3], R, FEATS)
