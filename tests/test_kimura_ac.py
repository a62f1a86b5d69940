"""Kimura & Kobayashi's actor-critic against the exact stationary limit of its direction.

Setup (``test_value_critic.population_rollout``): 3 learners, each its own random 4-state MDP
and fixed sigmoid policy (one-hot features), γ = 0.8, 256 chains × 1000 steps per learner. The
limit g(V̂, λ) of the running mean of δ_v z is derived in :mod:`torchrl_nsg.objectives.kimura_ac`;
with the exact V_γ (any λ) or with λ = 1 (any V̂) it is the discounted gradient ∇^γR of eq 2.10,
``exact.discounted(...)["biased_gradient"]``.
"""

from __future__ import annotations

import pytest
import torch
from stream_helpers import drive_by_collector, small_slice
from tensordict import TensorDict
from test_value_critic import DTYPE, GAMMA, L, S, assert_same_state, population_rollout

from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives.kimura_ac import KimuraACLoss, exact_direction

#: the deliberately wrong value offset (as in test_ntd)
OFFSET = torch.tensor([1.0, -1.0, 2.0, 0.0], dtype=DTYPE)
N_CHAINS, STEPS = 256, 1000


@pytest.fixture(scope="module")
def data():
    from test_value_critic import dirichlet_mdps

    policy, exact, td = population_rollout(0, N_CHAINS, STEPS)
    P, R = dirichlet_mdps(L, S, 0)
    with torch.no_grad():
        pi, score = policy.table(torch.eye(S, dtype=DTYPE))
    return policy, exact, td, (P, R, pi, score)


def frozen_critic(v: torch.Tensor) -> TDLambdaValueCritic:
    return TDLambdaValueCritic(
        S, alpha_v=1.0, gamma=GAMMA, population_shape=(L,), v0=v, frozen=True
    )


def estimate(policy, v, td, lam: float) -> torch.Tensor:
    loss = KimuraACLoss(policy, frozen_critic(v), gamma=GAMMA, lam=lam)
    step = td.batch_size[-1] // 4
    for k in range(4):
        out = loss(td[..., k * step : (k + 1) * step])
    return out["pg_estimate"]


def test_exact_limit_special_cases(data):
    """The derived g(V̂, λ) is ∇^γR for V̂ = V_γ (any λ) and for λ = 1 (any V̂), and differs
    from it otherwise."""
    _, exact, _, mdp = data
    g = exact["biased_gradient"]
    for lam in (0.0, 0.5, 1.0):
        torch.testing.assert_close(
            exact_direction(*mdp, GAMMA, exact["value"], lam), g, atol=1e-10, rtol=0
        )
    wrong = exact["value"] + OFFSET
    torch.testing.assert_close(exact_direction(*mdp, GAMMA, wrong, 1.0), g, atol=1e-10, rtol=0)
    # the bias of λ < 1 with a wrong V̂ (0.043 here) is > 8x the tolerance of the wrong_v case
    assert (exact_direction(*mdp, GAMMA, wrong, 0.5) - g).abs().max() > 0.04


# Max-norm errors observed over 5 seeds (3 learners each, |∇^γR| ≤ 0.13, 256k steps per
# learner; the error of a running mean of correlated terms is ∝ 1/√n, larger for λ = 1, whose
# trace sums ~1/(1 − γ) scores, and for the wrong V̂, whose TD errors are larger): exact V,
# λ = 0.5: ≤ 0.00098; wrong V̂, λ = 1: ≤ 0.0026; wrong V̂, λ = 0.5: ≤ 0.0021. Tolerances are
# ~2x the worst observed; a missing γ in the trace or a δ taken after the critic's update moves
# the limit by O(|g|) = O(0.1), and the λ < 1 bias to be resolved is 0.043.
CASES = {"exact_v": (0.5, False), "lambda_one": (1.0, True), "wrong_v": (0.5, True)}
TOLS = {"exact_v": 0.002, "lambda_one": 0.005, "wrong_v": 0.005}


@pytest.mark.parametrize("case", sorted(CASES))
def test_direction_converges_to_exact_limit(data, case):
    policy, exact, td, mdp = data
    lam, wrong = CASES[case]
    v = exact["value"] + OFFSET if wrong else exact["value"]
    est = estimate(policy, v, td, lam)
    target = exact_direction(*mdp, GAMMA, v, lam)
    err = (est - target).abs().max().item()
    assert err < TOLS[case], err
    if case != "wrong_v":
        torch.testing.assert_close(target, exact["biased_gradient"], atol=1e-10, rtol=0)


def make_loss(policy, lstd: bool = False) -> KimuraACLoss:
    pop = policy.population_shape
    if lstd:
        critic = LSTDLambdaValueCritic(S, gamma=GAMMA, lam=0.5, population_shape=pop, solve="step")
    else:
        critic = TDLambdaValueCritic(S, alpha_v=0.2, gamma=GAMMA, lam=0.5, population_shape=pop)
    return KimuraACLoss(policy, critic, gamma=GAMMA, lam=0.7)


@pytest.mark.parametrize("lstd", [False, True])
def test_batched_equals_stepwise(lstd):
    """A learning critic and the policy trace: one slice of T steps == T slices of one step
    (same state, same running estimate; the slice direction is the mean of the T one-step
    directions)."""
    policy, _, td = small_slice()
    whole, steps = make_loss(policy, lstd), make_loss(policy, lstd)
    out = whole(td)
    dirs = []
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
        dirs.append(last["direction"])
    assert_same_state(whole, steps, atol=1e-10)
    torch.testing.assert_close(out["pg_estimate"], last["pg_estimate"], atol=1e-10, rtol=0)
    torch.testing.assert_close(out["direction"], torch.stack(dirs).mean(0), atol=1e-10, rtol=0)
    assert torch.isfinite(out["direction"]).all()


def test_one_step_direction_by_hand():
    """Two steps written out: z_1 = ψ_0, z_2 = γλψ_0 + ψ_1, direction δ_t z_t (frozen V̂ = 0,
    so δ_t = r_{t+1})."""
    policy, _, td = small_slice(steps=2)
    loss = KimuraACLoss(policy, frozen_critic(torch.zeros(L, S, dtype=DTYPE)), gamma=GAMMA, lam=0.6)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])  # [L, 3, 2, S]
    r = td["next", "reward"].squeeze(-1)
    z0 = psi[..., 0, :]
    z1 = GAMMA * 0.6 * z0 + psi[..., 1, :]
    g0 = (r[..., 0, None] * z0).mean(1)
    g1 = (r[..., 1, None] * z1).mean(1)
    out = loss(td)
    torch.testing.assert_close(out["direction"], (g0 + g1) / 2, atol=1e-12, rtol=0)
    torch.testing.assert_close(loss.z, z1, atol=1e-12, rtol=0)


def test_population_of_one_equals_single_learner():
    policy, _, td = small_slice()
    full = make_loss(policy)
    full(td)
    for i in range(L):
        single = SigmoidPolicy(S, theta0=policy.theta[i].detach())
        one = SigmoidPolicy(S, population_shape=(1,), theta0=policy.theta[i : i + 1].detach())
        a, b = make_loss(single), make_loss(one)
        oa, ob = a(td[i]), b(td[i : i + 1])
        torch.testing.assert_close(oa["direction"], full.direction()[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(ob["direction"][0], oa["direction"], atol=1e-12, rtol=0)
        torch.testing.assert_close(a.value_critic.v, full.value_critic.v[i], atol=1e-12, rtol=0)


def test_loss_gradient_is_minus_direction_and_sgd_step():
    policy, _, td = small_slice()
    out = make_loss(policy)(td)
    theta0 = policy.theta.detach().clone()
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)
    opt.zero_grad()
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["direction"], atol=0, rtol=0)
    opt.step()
    torch.testing.assert_close(policy.theta.detach(), theta0 + 0.05 * out["direction"])
    assert out["td_error"].shape == (L,)


def test_update_false_and_state_dict_resume():
    policy, _, td = small_slice()
    loss = make_loss(policy)
    loss(td[..., :10])
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    out = loss(td[..., 10:], update=False)
    for k, v in loss.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    assert torch.isnan(out["td_error"]).all()
    loss(TensorDict({}, batch_size=[]), update=False)
    ref = make_loss(policy)
    ref(td)
    resumed = make_loss(policy)
    resumed.load_state_dict(loss.state_dict())
    resumed(td[..., 10:])
    assert_same_state(ref, resumed)


def test_fault_is_contained_to_one_learner():
    policy, _, td = small_slice(steps=10)
    ref = make_loss(policy)
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make_loss(policy)
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(loss.direction()[[0, 2]], ref.direction()[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


def test_driven_by_collector():
    """``Collector`` on ``FiniteMDPEnv`` (one learner, 32 chains, actor held fixed): batches fed
    one by one == their concatenation, and the estimate with the exact V_γ approaches ∇^γR
    (32k transitions, 1/8 of the population tests': their tolerance scaled by √8 ≈ 3; observed
    0.0012-0.0029 over 4 env seeds)."""
    from test_value_critic import dirichlet_mdps

    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.exact import discounted

    P, R = dirichlet_mdps(1, S, 7)
    P, R = P[0], R[0]
    feats = torch.eye(S, dtype=DTYPE)
    policy = SigmoidPolicy(S, theta0=torch.tensor([0.5, -1.0, 0.3, 1.2], dtype=DTYPE))
    with torch.no_grad():
        pi, score = policy.table(feats)
    exact = discounted(P, R, pi, score, GAMMA)
    env = FiniteMDPEnv(P, R, feats, batch_size=[32], seed=123)
    chains, steps, batches = 32, 250, 4

    def critic():
        return TDLambdaValueCritic(S, alpha_v=1.0, gamma=GAMMA, v0=exact["value"], frozen=True)

    loss, out, whole, _ = drive_by_collector(
        env,
        policy,
        lambda: KimuraACLoss(policy, critic(), gamma=GAMMA, lam=0.5),
        chains=chains,
        steps=steps,
        batches=batches,
    )
    assert_same_state(loss, whole, atol=1e-10)
    err = (out["pg_estimate"] - exact["biased_gradient"]).abs().max().item()
    assert err < 3 * TOLS["exact_v"], err


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(lam=1.2), "lam"),
        (dict(lam=float("nan")), "lam"),
        (dict(lam_v=-0.1), "lam_v"),
        (dict(alpha_v=0.0), "alpha_v"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=f"^{field}:"):
        KimuraACLoss(policy, **kwargs)


def test_bad_critics_and_inputs():
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=r"^value_critic: population"):
        KimuraACLoss(policy, TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.9), gamma=0.9)
    with pytest.raises(ValueError, match=r"^value_critic: gamma"):
        KimuraACLoss(
            policy,
            TDLambdaValueCritic(S, alpha_v=0.1, gamma=0.5, population_shape=(L,)),
            gamma=0.9,
        )
    with pytest.raises(ValueError, match=r"^actor_network"):
        KimuraACLoss(torch.nn.Linear(2, 2), gamma=0.9)
    with pytest.raises(ValueError, match=r"^tensordict"):
        KimuraACLoss(policy, gamma=0.9)(TensorDict({}, batch_size=[]))
    with pytest.raises(ValueError, match=r"^lam"):
        exact_direction(*[torch.zeros(1)] * 4, 0.5, torch.zeros(1), 2.0)


def test_equals_ntd_with_zero_forgetting():
    """Ch. 3.2.4: "when β = 0, the NTD algorithm corresponds to a standard policy gradient
    algorithm (Kimura and Kobayashi, 1998)": with β = 0, α_w = 1 and λ_w = λ, NTD's ŵ after each
    step is Kimura's δ_v z (same learning critic, one-step slices)."""
    from torchrl_nsg.objectives import NTDLoss

    policy, _, td = small_slice(steps=8)
    kimura = make_loss(policy)
    ntd = NTDLoss(
        policy,
        TDLambdaValueCritic(S, alpha_v=0.2, gamma=GAMMA, lam=0.5, population_shape=(L,)),
        gamma=GAMMA,
        lam_w=0.7,
        beta=0.0,
        alpha_w=1.0,
    )
    for t in range(td.batch_size[-1]):
        g = kimura(td[..., t : t + 1])["direction"]
        w = ntd(td[..., t : t + 1])["npg_estimate"]
        torch.testing.assert_close(w, g, atol=1e-12, rtol=0)
