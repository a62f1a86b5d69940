"""Konda's actor-critic (compatible critic + LSTD(0) value baseline) against its exact target.

Exact targets (discounted form, see :mod:`torchrl_nsg.objectives.konda_ac`), for a fixed policy
with one-hot features:

* with the exact V_γ, or the learned LSTD(0) V̂, ĝ = F̂ŵ → F̄_a F̄_a⁻¹∇^γR = ∇^γR
  (``discounted(...)["biased_gradient"]``, eq 2.10);
* with a wrong V̂ = V_γ + c and λ = 0, ĝ → F̄_a w_b, w_b the biased compatible limit of
  ``test_ntd.exact_targets``; with λ = 1 the same wrong V̂ gives ∇^γR again (Theorem 2).

Data: the population of ``test_value_critic.population_rollout`` (3 learners, each its own random
4-state MDP and policy, 256 chains × 2000 steps per learner, γ = 0.8).
"""

from __future__ import annotations

import pytest
import torch
from stream_helpers import drive_by_collector, small_slice
from tensordict import TensorDict
from test_ntd import OFFSET, exact_targets, frozen_critic
from test_value_critic import (
    DTYPE,
    GAMMA,
    L,
    S,
    assert_same_state,
    dirichlet_mdps,
    population_rollout,
)

from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.exact import analyze, discounted
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives._exact_reference import angle_degrees
from torchrl_nsg.objectives.konda_ac import KondaActorCriticLoss

FEATS = torch.eye(S, dtype=DTYPE)


@pytest.fixture(scope="module")
def data():
    """``(policy, exact discounted, P, R, td, F̄_a)`` of the 3-learner population."""
    policy, exact, td = population_rollout(0, 256, 2000)
    P, R = dirichlet_mdps(L, S, 0)
    with torch.no_grad():
        pi, score = policy.table(FEATS)
    Fa = analyze(P, R, pi, score, natural=())["fisher_action"]
    return policy, exact, P, R, td, Fa


# Observed over 5 seeds (3 learners each, |∇^γR| ≤ 0.124, max-norm errors): exact V_γ after
# 512k transitions per learner ≤ 0.0006; learned LSTD(0) after the first 256k ≤ 0.0009; wrong
# V̂, λ = 0, to its biased limit ≤ 0.0017; wrong V̂, λ = 1, to ∇^γR ≤ 0.0015. The wrong-V̂ bias
# to be detected is 0.055–0.115 (0.077 here). Tolerances ~2.5x the worst observed.
TOL_EXACT_V = 0.0015
TOL_LSTD = 0.0025
TOL_WRONG = 0.004


def test_exact_value_gives_biased_gradient(data):
    policy, exact, P, R, td, _ = data
    loss = KondaActorCriticLoss(policy, frozen_critic(exact["value"]), gamma=GAMMA)
    loss.set_exact_reference(P, R, FEATS)
    out = loss(td)
    target = exact["biased_gradient"]
    err = (out["gradient_estimate"] - target).abs().max().item()
    assert err < TOL_EXACT_V, err
    # the angle to the exact ∇R is that of ∇^γR up to the estimation error (0.4° here: an
    # error of 0.0015 turns a vector of norm ≥ 0.05 by ≤ 1.7°)
    with torch.no_grad():
        pi, score = policy.table(FEATS)
    grad = analyze(P, R, pi, score, natural=())["policy_gradient"]
    ref_angle = angle_degrees(target, grad)
    assert (out["angle_to_exact"] - ref_angle).abs().max().item() < 2.0


def test_learned_lstd0_baseline_gives_biased_gradient(data):
    """The thesis's setting: the default LSTD(0) value baseline, λ = 0 (256k transitions)."""
    policy, exact, _, _, td, _ = data
    loss = KondaActorCriticLoss(policy, gamma=GAMMA)
    out = loss(td[..., :1000])
    err = (out["gradient_estimate"] - exact["biased_gradient"]).abs().max().item()
    assert err < TOL_LSTD, err
    assert isinstance(loss.value_critic, LSTDLambdaValueCritic)


def test_wrong_value_biased_at_lambda0_not_at_lambda1(data):
    policy, exact, P, R, td, Fa = data
    _, w_biased = exact_targets(policy, P, R, exact)
    biased = torch.einsum("lij,lj->li", Fa, w_biased)
    target = exact["biased_gradient"]
    bias = (biased - target).abs().max().item()
    assert bias > 10 * TOL_WRONG, bias
    v_hat = exact["value"] + OFFSET
    g0 = KondaActorCriticLoss(policy, frozen_critic(v_hat), gamma=GAMMA, lam_w=0.0)(td)
    g1 = KondaActorCriticLoss(policy, frozen_critic(v_hat), gamma=GAMMA, lam_w=1.0)(td)
    g0, g1 = g0["gradient_estimate"], g1["gradient_estimate"]
    assert (g0 - biased).abs().max().item() < TOL_WRONG
    assert (g1 - target).abs().max().item() < TOL_WRONG
    assert (g0 - target).abs().max().item() > 0.8 * bias


def test_lambda0_estimate_is_mean_score_times_td_error():
    """At λ = 0, F̂ŵ = F̂(nF̂ + ϱI)⁻¹Σψδ = mean ψ_t δ_t up to the ridge (ϱ/n relative)."""
    policy, exact, td = population_rollout(5, 3, 40)
    v = exact["value"] + 0.3
    loss = KondaActorCriticLoss(policy, frozen_critic(v), gamma=GAMMA)
    out = loss(td)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])  # [L, 3, T, S]
    vs = torch.gather(v.unsqueeze(1).expand(L, 3, S), 2, td["state"])
    vn = torch.gather(v.unsqueeze(1).expand(L, 3, S), 2, td["next", "state"])
    delta = td["next", "reward"].squeeze(-1) + GAMMA * vn - vs
    ref = (psi * delta.unsqueeze(-1)).mean((1, 2))
    torch.testing.assert_close(out["gradient_estimate"], ref, atol=1e-8, rtol=0)
    torch.testing.assert_close(out["td_error"], delta.mean((1, 2)), atol=1e-12, rtol=0)


VARIANTS = {
    "lam0": dict(lam_w=0.0, beta=0.95),
    "lam07": dict(lam_w=0.7, beta=0.9),
}


def make_loss(policy, name: str) -> KondaActorCriticLoss:
    return KondaActorCriticLoss(policy, gamma=GAMMA, **VARIANTS[name])


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_batched_equals_stepwise(name):
    """Learning LSTD(0) critic, forgetting, traces: one slice of T steps == T slices of 1."""
    policy, _, td = small_slice()
    whole, steps = make_loss(policy, name), make_loss(policy, name)
    out = whole(td)
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
    assert_same_state(whole, steps, atol=1e-12)
    torch.testing.assert_close(
        out["gradient_estimate"], last["gradient_estimate"], atol=1e-10, rtol=0
    )
    assert torch.isfinite(out["gradient_estimate"]).all()


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_population_of_one_equals_single_learner(name):
    policy, _, td = small_slice()
    full = make_loss(policy, name)
    ref = full(td)["gradient_estimate"]
    for i in range(L):
        single = SigmoidPolicy(S, theta0=policy.theta[i].detach())
        one = SigmoidPolicy(S, population_shape=(1,), theta0=policy.theta[i : i + 1].detach())
        a = make_loss(single, name)(td[i])["gradient_estimate"]
        b = make_loss(one, name)(td[i : i + 1])["gradient_estimate"]
        torch.testing.assert_close(a, ref[i], atol=1e-10, rtol=0)
        torch.testing.assert_close(b[0], a, atol=1e-10, rtol=0)


def test_loss_gradient_is_minus_estimate_and_sgd_step():
    policy, _, td = small_slice()
    P, R = dirichlet_mdps(L, S, 5)  # population_rollout(5, ...)'s MDPs
    loss = make_loss(policy, "lam0")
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
    with torch.no_grad():
        pi, score = policy.table(FEATS)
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
    loss = make_loss(policy, "lam07")
    loss(td[..., :10])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    loss(td[..., 10:], update=False)
    for k, v in loss.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    out = loss(TensorDict({}, batch_size=[]), update=False)
    assert torch.isfinite(out["gradient_estimate"]).all()


def test_state_dict_resume():
    policy, _, td = small_slice()
    ref = make_loss(policy, "lam07")
    ref(td)
    first = make_loss(policy, "lam07")
    first(td[..., :13])
    resumed = make_loss(policy, "lam07")
    resumed.load_state_dict(first.state_dict())
    resumed(td[..., 13:])
    assert_same_state(ref, resumed)


def test_set_keys():
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy, "lam07")
    ref_out = ref(td)
    renamed = td.clone().rename_key_("observation", "phi").rename_key_(("next", "reward"), "r")
    loss = make_loss(policy, "lam07")
    loss.set_keys(observation="phi", reward="r")
    out = loss(renamed)
    torch.testing.assert_close(out["gradient_estimate"], ref_out["gradient_estimate"])
    with pytest.raises(ValueError):
        loss.set_keys(nonsense="x")


def test_fault_is_contained_to_one_learner():
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy, "lam0")(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    out = make_loss(policy, "lam0")(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(
        out["gradient_estimate"][[0, 2]], ref["gradient_estimate"][[0, 2]], atol=0, rtol=0
    )
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


def test_driven_by_collector():
    """``torchrl.collectors.Collector`` on ``FiniteMDPEnv`` (one learner, 64 chains, 8 batches
    of 250 steps, LSTD(0) baseline): batches one by one == their concatenation, and ĝ → ∇^γR
    (128k transitions, half the learned-baseline test's: its tolerance scaled by √2; observed
    0.0002)."""

    P, R = dirichlet_mdps(1, S, 7)
    P, R = P[0], R[0]
    policy = SigmoidPolicy(S, theta0=torch.tensor([0.5, -1.0, 0.3, 1.2], dtype=DTYPE))
    with torch.no_grad():
        pi, score = policy.table(FEATS)
    target = discounted(P, R, pi, score, GAMMA)["biased_gradient"]
    env = FiniteMDPEnv(P, R, FEATS, batch_size=[64], seed=123)
    chains, steps, batches = 64, 250, 8
    loss, out, whole, _ = drive_by_collector(
        env,
        policy,
        lambda: KondaActorCriticLoss(policy, gamma=GAMMA),
        chains=chains,
        steps=steps,
        batches=batches,
    )
    assert_same_state(loss, whole)
    err = (out["gradient_estimate"] - target).abs().max().item()
    assert err < 2**0.5 * TOL_LSTD, err


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(lam_w=1.5), "lam_w"),
        (dict(beta=-0.1), "beta"),
        (dict(beta=1.01), "beta"),
        (dict(ridge=-1.0), "ridge"),
        (dict(ridge=float("nan")), "ridge"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=f"^{field}"):
        KondaActorCriticLoss(policy, **kwargs)


def test_bad_critics_and_references():
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=r"^value_critic: population"):
        KondaActorCriticLoss(policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.9), gamma=0.9)
    with pytest.raises(ValueError, match=r"^value_critic: gamma"):
        KondaActorCriticLoss(
            policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.5, population_shape=(L,)), gamma=0.9
        )
    with pytest.raises(ValueError, match=r"^actor_network"):
        KondaActorCriticLoss(torch.nn.Linear(2, 2))
    loss = KondaActorCriticLoss(policy)
    P, R = dirichlet_mdps(L, S, 0)
    with pytest.raises(ValueError, match=r"^features"):
        loss.set_exact_reference(P, R, torch.eye(S + 1, dtype=DTYPE))
