"""LSLSD(λ)-PG (ch. 4.3, eq 4.15/4.20, Algorithms 2/3) against the exact ∇R of layer 1.

Setup of the convergence tests: one MDP per task (the 3-state torus of ch. 4.4 with its goal
reward, and the fig 4.2 MDP ``gamma_trap_three_state``), generator seed 0, θ = the generator's θ0
(Gaussian 3×3 features used by both the policy and the LSD critic, as in the thesis), held fixed;
a population of N = 64 independent learners, each its own chain (the vectorized simulator of
``test_lsd_critic``, s₀ ~ d), T = 2000 steps fed in 4 slices of 500, β = 1, λ = 0. The estimate is
a ratio of time averages: its error, and so its angle to ∇R, decays like T^-1/2 (the angle should
halve from T/4 to T). Observed numbers are printed with ``-s``.
"""

from __future__ import annotations

import math

import pytest
import torch
from stream_helpers import drive_by_collector
from tensordict import TensorDict
from test_lsd_critic import simulate

from torchrl_nsg.envs import gamma_trap_three_state, torus
from torchrl_nsg.exact import analyze, average_reward, discounted
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.objectives.lslsd_pg import BASELINES, LSLSDPGLoss, estimate_epsilon

DTYPE = torch.float64
N, T, SLICES = 64, 2000, 4


def make_mdp(name: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    if name == "torus":
        return torus(3, generator=g)
    return gamma_trap_three_state(generator=g)


def rollout(mdp, policy, steps: int, seed: int) -> TensorDict:
    """Transitions ``[*pop, steps]`` of one chain per learner of ``policy`` on ``mdp``."""
    pop = policy.population_shape
    with torch.no_grad():
        pi, _ = policy.table(mdp.features)
    n = pop[0] if pop else 1
    pi = pi.expand(n, *pi.shape[-2:])
    P = mdp.P.expand(n, *mdp.P.shape[-3:])
    states, actions = simulate(P, pi, steps, torch.Generator().manual_seed(seed))
    F = mdp.features
    s, s1 = states[:, :-1], states[:, 1:]
    td = TensorDict(
        {
            "observation": F[s],
            "action": actions,
            ("next", "observation"): F[s1],
            ("next", "reward"): mdp.R[s, actions, s1].unsqueeze(-1),
            "state": s,
        },
        batch_size=[n, steps],
    )
    return td if pop else td[0]


RESULTS: dict = {}


@pytest.fixture(scope="module", params=["torus", "gamma_trap"])
def runs(request):
    """Per baseline: the angles ``[SLICES, N]`` after each slice and the final estimates."""
    mdp = make_mdp(request.param)
    policy = SigmoidPolicy(3, population_shape=(N,), theta0=mdp.theta0)
    td = rollout(mdp, policy, T, seed=1)
    grad = analyze(mdp.P, mdp.R, *policy.table(mdp.features), natural=())["policy_gradient"][0]
    out = {}
    for baseline in BASELINES:
        loss = LSLSDPGLoss(policy, baseline=baseline, P=mdp.P, R=mdp.R, features=mdp.features)
        step = T // SLICES
        angles = []
        for k in range(SLICES):
            res = loss(td[..., k * step : (k + 1) * step])
            angles.append(res["angle_to_exact"])
        out[baseline] = (torch.stack(angles), res["pg_estimate"])
        a = torch.stack(angles).mean(-1).tolist()
        var = res["pg_estimate"].var(0).sum().item()
        print(
            f"\n{request.param:>10s} {baseline:>6s}: mean angle after "
            f"{[step * (k + 1) for k in range(SLICES)]} steps = {[round(x, 2) for x in a]} deg;"
            f" population variance (trace) {var:.3g}"
        )
    return request.param, grad.detach(), out


# Mean angle (degrees) over the 64 learners after 2000 steps, seed 0 (the rate check below needs
# no seed luck: T^-1/2 predicts a ratio 0.5 from 500 to 2000 steps, observed 0.43-0.49, we ask
# for < 0.75):
#   torus:      none 3.97, b 1.51, b* 1.34   (after 500 steps: 8.1, 3.2, 2.85)
#   gamma_trap: none ~85 (see below), b 0.76, b* 0.65   (after 500 steps: 1.78, 1.43)
# The mean over 64 learners has a relative standard error of ~10%; tolerances are 2x the
# observed. A wrong estimator (e.g. a missing LSD term) is tens of degrees off.
ANGLE_TOL = {
    ("torus", "none"): 8.0,
    ("torus", "b"): 3.0,
    ("torus", "b_star"): 2.7,
    ("gamma_trap", "b"): 1.5,
    ("gamma_trap", "b_star"): 1.3,
}


@pytest.mark.parametrize("baseline", BASELINES)
def test_converges_to_exact_direction(runs, baseline):
    name, grad, out = runs
    angles, est = out[baseline]
    if (name, baseline) == ("gamma_trap", "none"):
        # Without a baseline the fig 4.2 rewards (±c/Z, ±2/Z with Z ≈ (2 − 2c)/3 ≈ 0.02: |r| up
        # to ~100 while R ≤ 1) give a per-learner variance (trace 108 at T = 2000) far above
        # ‖∇R‖² = 0.12: the angle stays ~90° at any affordable T. Unbiasedness is checked on the
        # population mean instead: within 4 standard errors of ∇R in every component.
        se = est.std(0) / math.sqrt(N)
        assert ((est.mean(0) - grad).abs() < 4 * se).all(), (est.mean(0), grad, se)
        assert est.var(0).sum() > 100 * grad.pow(2).sum()  # the reason for the baselines
        return
    mean = angles.mean(-1)
    assert mean[-1] < ANGLE_TOL[name, baseline], mean
    assert mean[-1] < 0.75 * mean[0], mean


def test_b_star_has_lower_variance(runs):
    """Variance across the population (trace of the covariance of the final estimates):
    observed torus none 1.05e-4, b 1.88e-5, b* 1.79e-5; gamma_trap none 108, b 7.65e-5,
    b* 5.35e-5. The trace of a sample covariance of 64 learners has a relative standard error of
    ~18% (less for the ratio: the estimators share their data), so 0.3 against none (observed
    0.17 and 1e-6) is many sigmas away; b* against b is a closer call (observed 0.95 and 0.70)."""
    name, _, out = runs
    var = {b: out[b][1].var(0).sum().item() for b in BASELINES}
    assert var["b_star"] < 0.3 * var["none"], var
    assert var["b"] < 0.3 * var["none"], var
    if name == "gamma_trap":
        # b* weights the fit by ‖ψ + ∇ln d‖², which varies much more on this MDP
        assert var["b_star"] < 0.9 * var["b"], var
    else:
        assert var["b_star"] < 1.2 * var["b"], var


# ----- algebra ---------------------------------------------------------------------------------
def small_data(steps: int = 24, chains: int = 2):
    """3 learners × ``chains`` chains on the torus, each learner its own θ."""
    mdp = make_mdp("torus", seed=3)
    theta = mdp.theta0 + 0.3 * torch.randn(3, 3, generator=torch.Generator().manual_seed(4))
    policy = SigmoidPolicy(3, population_shape=(3,), theta0=theta)
    flat = SigmoidPolicy(
        3, population_shape=(3 * chains,), theta0=theta.repeat_interleave(chains, 0)
    )
    td = rollout(mdp, flat, steps, seed=5).reshape(3, chains, steps)
    return mdp, policy, td


def make_loss(policy, baseline: str, chains: int = 2) -> LSLSDPGLoss:
    return LSLSDPGLoss(
        policy, baseline=baseline, lam=0.5, beta=0.9, chain_shape=(chains,) if chains else ()
    )


def state_of(loss: LSLSDPGLoss) -> dict[str, torch.Tensor]:
    return {k: v for k, v in loss.state_dict().items() if v.is_floating_point()}


@pytest.mark.parametrize("baseline", BASELINES)
def test_batched_equals_stepwise(baseline):
    """Forgetting, λ > 0, chains: one slice of T steps == T slices of one step (1e-10)."""
    _, policy, td = small_data()
    whole, steps = make_loss(policy, baseline), make_loss(policy, baseline)
    out = whole(td)
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
    for k, v in state_of(whole).items():
        torch.testing.assert_close(v, state_of(steps)[k], atol=1e-10, rtol=0, msg=k)
    torch.testing.assert_close(out["pg_estimate"], last["pg_estimate"], atol=1e-10, rtol=0)
    assert torch.isfinite(out["pg_estimate"]).all()


@pytest.mark.parametrize("baseline", BASELINES)
def test_plug_in_equals_direct_average(baseline):
    """The statistics give exactly eq 4.20 with the final Ω, υ: the forgotten average of
    (ψ_t + Ωᵀφ(s_t))(r_{t+1} − υᵀx_t), written out here, averaged over the chains."""
    _, policy, td = small_data()
    loss = make_loss(policy, baseline)
    out = loss(td)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])
    lsd = loss.lsd_critic.lsd(td["observation"])
    x = torch.cat([td["observation"] - td["next", "observation"], torch.ones(3, 2, 24, 1)], -1)
    rho = (x * loss.upsilon[:, None, None, :]).sum(-1)
    r = td["next", "reward"].squeeze(-1)
    w = 0.9 ** torch.arange(23, -1, -1, dtype=DTYPE)
    g = ((psi + lsd) * ((r - rho) * w).unsqueeze(-1)).sum(-2) / w.sum()
    torch.testing.assert_close(out["pg_estimate"], g.mean(1), atol=1e-12, rtol=0)
    if baseline == "none":
        assert (loss.upsilon == 0).all()
    # ψ was written into the tensordict under the critic's score key
    torch.testing.assert_close(td["score"], psi, atol=0, rtol=0)


def test_b_star_weights_follow_algorithm_3():
    """X = Σ β^{T-1-t} w_t x_t x_tᵀ with w_t = ‖ψ_t + Ω_tᵀφ(s_t)‖², Ω_t after step t."""
    _, policy, td = small_data(steps=6, chains=1)
    td = td[:, 0]
    loss = LSLSDPGLoss(policy, baseline="b_star", beta=0.9)
    loss(td)
    critic = LSDCritic(3, 3, beta=0.9, population_shape=(3,))
    X = torch.zeros(3, 4, 4, dtype=DTYPE)
    for t in range(6):
        om = critic.update(td[:, t : t + 1])
        phi = td["observation"][:, t]
        g = td["score"][:, t] + (phi.unsqueeze(-2) @ om).squeeze(-2)
        x = torch.cat([phi - td["next", "observation"][:, t], torch.ones(3, 1)], -1)
        X = 0.9 * X + g.pow(2).sum(-1)[:, None, None] * x.unsqueeze(-1) * x.unsqueeze(-2)
    torch.testing.assert_close(loss.X, X, atol=1e-12, rtol=0)


def test_population_of_one_equals_single_learner():
    _, policy, td = small_data(chains=1)
    td = td[:, 0]
    full = LSLSDPGLoss(policy, baseline="b_star", lam=0.3, beta=0.95)
    full(td)
    for i in range(3):
        theta = policy.theta[i].detach()
        single = LSLSDPGLoss(SigmoidPolicy(3, theta0=theta), baseline="b_star", lam=0.3, beta=0.95)
        one = LSLSDPGLoss(
            SigmoidPolicy(3, population_shape=(1,), theta0=theta[None]),
            baseline="b_star",
            lam=0.3,
            beta=0.95,
        )
        a, b = single(td[i])["pg_estimate"], one(td[i : i + 1])["pg_estimate"]
        torch.testing.assert_close(a, full.estimate()[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(b[0], a, atol=1e-12, rtol=0)


def test_loss_gradient_is_minus_estimate_and_sgd_step():
    _, policy, td = small_data()
    loss = make_loss(policy, "b")
    out = loss(td)
    theta0 = policy.theta.detach().clone()
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)
    opt.zero_grad()
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["pg_estimate"], atol=0, rtol=0)
    opt.step()
    torch.testing.assert_close(policy.theta.detach(), theta0 + 0.05 * out["pg_estimate"])
    torch.testing.assert_close(out["pg_norm"], out["pg_estimate"].norm(dim=-1))
    assert "angle_to_exact" not in out.keys()


def test_update_false_and_state_dict_resume():
    _, policy, td = small_data()
    ref = make_loss(policy, "b_star")
    ref(td)
    first = make_loss(policy, "b_star")
    first(td[..., :10])
    before = {k: v.clone() for k, v in first.state_dict().items()}
    first(td[..., 10:], update=False)
    for k, v in first.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    resumed = make_loss(policy, "b_star")
    resumed.load_state_dict(first.state_dict())
    out = resumed(td[..., 10:])
    torch.testing.assert_close(out["pg_estimate"], ref.estimate(), atol=1e-10, rtol=0)


def test_exact_reference_follows_the_policy():
    mdp, policy, td = small_data()
    loss = make_loss(policy, "b")
    loss.set_exact_reference(mdp.P, mdp.R, mdp.features)
    out = loss(td)
    grad = analyze(mdp.P, mdp.R, *policy.table(mdp.features), natural=())["policy_gradient"]
    torch.testing.assert_close(out["exact_gradient"], grad, atol=1e-12, rtol=0)
    cos = torch.nn.functional.cosine_similarity(out["pg_estimate"], grad, dim=-1)
    torch.testing.assert_close(out["angle_to_exact"], torch.rad2deg(torch.arccos(cos)))
    with torch.no_grad():
        policy.theta.add_(1.0)
    moved = loss(td, update=False)["exact_gradient"]
    assert (moved - grad).abs().max() > 1e-3


def test_fault_is_contained_to_one_learner():
    _, policy, td = small_data()
    ref = make_loss(policy, "b")
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make_loss(policy, "b")
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(out["pg_estimate"][[0, 2]], ref.estimate()[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


# ----- Lemma 1 ---------------------------------------------------------------------------------
def test_estimate_epsilon_matches_exact():
    """ε(γ) of eq 2.11 from samples (LSD critic + LSTD(0) V̂, both complete on 3 states) against
    ``discounted(...)["epsilon"]``. Observed at T = 2000, mean over 64 learners
    (exact → estimated): γ = 0.3: 0.200 → 0.202, 0.6: 0.111 → 0.115, with a spread across
    learners of ~0.015 (standard error of the mean ~0.002); the ratio estimator has an O(1/T)
    bias. Tolerance 0.012 (~5 standard errors)."""
    mdp = make_mdp("torus")
    policy = SigmoidPolicy(3, population_shape=(N,), theta0=mdp.theta0)
    td = rollout(mdp, policy, T, seed=2)
    with torch.no_grad():
        pi, score = policy.table(mdp.features)
        td["score"] = policy.score(td["observation"], td["action"])
    lsd = LSDCritic(3, 3, population_shape=(N,))
    lsd.update(td)
    got, want = [], []
    for gamma in (0.3, 0.6):
        value = LSTDLambdaValueCritic(3, gamma=gamma, population_shape=(N,))
        value.update(td)
        got.append(estimate_epsilon(td, policy, lsd, value).mean().item())
        want.append(discounted(mdp.P, mdp.R, pi[0], score[0], gamma)["epsilon"].item())
    print(f"\nepsilon exact {want}, estimated {got}")
    for g, w in zip(got, want, strict=True):
        assert abs(g - w) < 0.012, (got, want)
    assert got[0] > got[1]


# ----- drivers ---------------------------------------------------------------------------------
def test_driven_by_collector():
    """``Collector`` on ``FiniteMDPEnv`` (one learner, 32 chains = ``chain_shape``): consecutive
    batches continue the chains, feeding them one by one equals feeding their concatenation,
    and the b* estimate points to ∇R (observed 0.04° after 32 × 1000 transitions; one chain of
    2000 gives ~1.3° in the population test, and averaging 32 chains of 1000 divides the noise
    by ~4: ~0.3° expected, tolerance 1°)."""

    from torchrl_nsg.envs import FiniteMDPEnv

    mdp = make_mdp("torus")
    policy = SigmoidPolicy(3, theta0=mdp.theta0)
    chains, steps, batches = 32, 250, 4
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[chains], seed=11)
    kw = dict(baseline="b_star", chain_shape=(chains,), P=mdp.P, R=mdp.R, features=mdp.features)
    _, out, _, ref = drive_by_collector(
        env,
        policy,
        lambda: LSLSDPGLoss(policy, **kw),
        chains=chains,
        steps=steps,
        batches=batches,
    )
    torch.testing.assert_close(out["pg_estimate"], ref["pg_estimate"], atol=1e-10, rtol=0)
    print(f"\ncollector angle {out['angle_to_exact'].item():.2f} deg")
    assert out["angle_to_exact"].item() < 1.0


def test_gym_env_with_plain_optimizer():
    """``torchrl.envs.GymEnv("torchrl_nsg/Torus-v0")`` (7 states, one chain) through
    ``Collector``, LSLSD(0)-PG:b with β = 0.99 and ``torch.optim.SGD``: the average reward
    R(θ) = d(0) rises (observed 0.171 → 0.460 after 58 updates of 100 steps; asked: +0.2).
    The action spec must be categorical:
    GymEnv's default one-hot encoding misreads the policy's integer actions."""
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    import torchrl_nsg.envs  # noqa: F401  (registers the gymnasium ids)

    env = GymEnv("torchrl_nsg/Torus-v0", categorical_action_encoding=True)
    mdp = env._env.unwrapped.mdp
    env.set_seed(3)
    policy = SigmoidPolicy(mdp.n_features, theta0=mdp.theta0)

    def reward() -> float:
        with torch.no_grad():
            return average_reward(mdp.P, mdp.R, policy.table(mdp.features)[0]).item()

    r0 = reward()
    loss = LSLSDPGLoss(policy, baseline="b", beta=0.99)
    opt = torch.optim.SGD(policy.parameters(), lr=2.0)
    collector = Collector(
        env, policy, frames_per_batch=100, total_frames=6000, auto_register_policy_transforms=False
    )
    try:
        for k, td in enumerate(collector):
            out = loss(td)
            if k >= 2:  # a short pre-learning period, as in ch. 4.4.2
                opt.zero_grad()
                out["loss_actor"].backward()
                opt.step()
    finally:
        collector.shutdown()
    print(f"\ngym torus R {r0:.3f} -> {reward():.3f}")
    assert reward() > r0 + 0.2


# ----- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(baseline="optimal"), "baseline"),
        (dict(beta=1.5), "beta"),
        (dict(beta=-0.1), "beta"),
        (dict(lam=1.0), "lam"),
        (dict(sign="minus"), "sign"),
        (dict(ridge=-1.0), "ridge"),
        (dict(chain_shape=(0,)), "chain_shape"),
        (dict(chain_shape="x"), "chain_shape"),
        (dict(P=torch.ones(3, 2, 3) / 3), "P"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(3, population_shape=(2,))
    with pytest.raises(ValueError, match=f"^{field}"):
        LSLSDPGLoss(policy, **kwargs)


def test_bad_critic_and_data():
    policy = SigmoidPolicy(3, population_shape=(2,))
    with pytest.raises(ValueError, match=r"^actor_network"):
        LSLSDPGLoss(torch.nn.Linear(3, 2))
    with pytest.raises(ValueError, match=r"^lsd_critic: population"):
        LSLSDPGLoss(policy, LSDCritic(3, 3, population_shape=(3,)))
    with pytest.raises(ValueError, match=r"^lsd_critic: n_params"):
        LSLSDPGLoss(policy, LSDCritic(3, 4, population_shape=(2,)))
    with pytest.raises(ValueError, match=r"^lsd_critic: expected"):
        LSLSDPGLoss(policy, torch.nn.Linear(3, 2))
    with pytest.raises(ValueError, match=r"^beta"):
        LSLSDPGLoss(policy, LSDCritic(3, 3, beta=0.9, population_shape=(2,)), beta=0.5)
    mdp = make_mdp("torus")
    with pytest.raises(ValueError, match=r"^features"):
        LSLSDPGLoss(policy).set_exact_reference(mdp.P, mdp.R, torch.zeros(3, 4, dtype=DTYPE))
    loss = LSLSDPGLoss(policy)
    td = rollout(mdp, SigmoidPolicy(3, population_shape=(3,)), 5, seed=0)
    with pytest.raises(ValueError, match=r"^tensordict"):
        loss(td)


def test_set_keys_and_missing_keys():
    """Renamed entries via ``set_keys`` give the same estimate; a missing entry is named."""
    _, policy, td = small_data(steps=10)
    ref = make_loss(policy, "b")(td.clone())
    renamed = td.clone().rename_key_("observation", "phi").rename_key_(("next", "reward"), "r")
    loss = make_loss(policy, "b")
    loss.set_keys(observation="phi", reward="r")
    torch.testing.assert_close(loss(renamed)["pg_estimate"], ref["pg_estimate"], atol=0, rtol=0)
    with pytest.raises(ValueError, match=r"^reward: key"):
        make_loss(policy, "b")(td.exclude(("next", "reward")))
