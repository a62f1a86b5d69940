"""Model-free NSG (Theorem 3 with an LSLSD critic) against the exact G_ι⁺∇R of layer 1.

Setup of the convergence tests: three MDPs — ``three_state`` (tables 3.5/3.6, 2-dim features,
θ = (0.3, −0.1)), the 3-state torus of ch. 4.4 (generator seed 0, its θ0, Gaussian 3×3
features) and a random 5-state MDP (Dirichlet(1) rows, N(0, 1) rewards, Gaussian 5×5 features,
θ ~ N(0, 0.5²), seed 7) — each with a sigmoid policy held fixed; a population of N = 64
independent learners, each its own chain (s₀ ~ d), T = 2000 steps fed in 4 slices of 500, β = 1.
The LSD critic uses the one-hot state basis (so it can represent ∇ln d on every MDP, also where
the policy's features cannot: three_state), either learned (LSLSD(0)) or frozen at the exact LSD
(isolating the regression from the LSD error). The targets are ``analyze(...)["nsg"]`` (ι = 1)
and ``analyze(...)["kakade_npg"]`` (ι = 0). Both estimators are sample averages, so their
relative error decays like T^-1/2 (the gradient estimator with a constant α_w also has a
transient of ~1/(α_w λ_min(G)) steps and a floor ∝ √α_w). Observed numbers print with ``-s``.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from test_lsd_critic import simulate
from test_value_critic import dirichlet_mdps

from torchrl_nsg.envs import three_state, torus
from torchrl_nsg.exact import analyze
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.objectives.nsg import NSGLoss, exact_interpolated_npg

DTYPE = torch.float64
N, T, SLICES = 64, 2000, 4


def make_case(name: str):
    """``(P, R, features, θ)`` of the three test MDPs."""
    if name == "three_state":
        m = three_state()
        return m.P, m.R, m.features, torch.tensor([0.3, -0.1], dtype=DTYPE)
    if name == "torus":
        m = torus(3, generator=torch.Generator().manual_seed(0))
        return m.P, m.R, m.features, m.theta0
    P, R = dirichlet_mdps(1, 5, 7)
    g = torch.Generator().manual_seed(8)
    feats = torch.randn(5, 5, generator=g, dtype=DTYPE)
    return P[0], R[0], feats, 0.5 * torch.randn(5, generator=g, dtype=DTYPE)


def rollout(P, R, feats, policy, steps: int, seed: int) -> TensorDict:
    """Transitions ``[n, steps]`` (one chain per learner of ``policy``, s₀ ~ d), with the one-hot
    state basis under ``"onehot"`` / ``("next", "onehot")``; ``[steps]`` for no population."""
    pop = policy.population_shape
    n = pop[0] if pop else 1
    with torch.no_grad():
        pi, _ = policy.table(feats)
    pi = pi.expand(n, *pi.shape[-2:])
    S = P.shape[-1]
    states, actions = simulate(
        P.expand(n, *P.shape[-3:]), pi, steps, torch.Generator().manual_seed(seed)
    )
    s, s1 = states[:, :-1], states[:, 1:]
    eye = torch.eye(S, dtype=DTYPE)
    td = TensorDict(
        {
            "observation": feats[s],
            "onehot": eye[s],
            "action": actions,
            ("next", "observation"): feats[s1],
            ("next", "onehot"): eye[s1],
            ("next", "reward"): R[s, actions, s1].unsqueeze(-1),
            "state": s,
        },
        batch_size=[n, steps],
    )
    return td if pop else td[0]


def onehot_loss(policy, P, R, feats, *, exact_lsd: bool, **kwargs) -> NSGLoss:
    """NSG loss whose LSD critic uses the one-hot basis: learned, or frozen at the exact LSD."""
    S, d = P.shape[-1], policy.n_features
    critic = LSDCritic(S, d, population_shape=policy.population_shape)
    if exact_lsd:
        with torch.no_grad():
            L = analyze(P, R, *policy.table(feats), natural=())["lsd"]
        critic.omega.copy_(L.expand_as(critic.omega))
    loss = NSGLoss(policy, critic, train_critic=not exact_lsd, P=P, R=R, features=feats, **kwargs)
    loss.set_keys(lsd_observation="onehot", next_lsd_observation=("next", "onehot"))
    return loss


def test_exact_interpolation_matches_analyze():
    """ι = 1 is the NSG, ι = 0 Kakade's F̄_a⁻¹∇R, residuals at rounding level, and
    G_ι w = ∇R in between (checked against an explicit solve)."""
    for name in ("three_state", "torus", "dirichlet5"):
        P, R, feats, theta = make_case(name)
        policy = SigmoidPolicy(feats.shape[-1], theta0=theta)
        with torch.no_grad():
            pi, score = policy.table(feats)
        an = analyze(P, R, pi, score)
        for iota, key in ((1.0, "nsg"), (0.0, "kakade_npg")):
            w, res = exact_interpolated_npg(P, R, pi, score, iota)
            torch.testing.assert_close(w, an[key], atol=1e-12, rtol=1e-10)
            assert res < 1e-12
        G = an["fisher_action"] + 0.3 * an["fisher_state"]
        w, res = exact_interpolated_npg(P, R, pi, score, 0.3)
        torch.testing.assert_close(w, torch.linalg.solve(G, an["policy_gradient"]))
        assert res < 1e-12


RUNS = [
    ("least_squares_b", 1.0, False),
    ("least_squares", 1.0, False),
    ("least_squares", 1.0, True),
    ("least_squares", 0.0, False),
    ("least_squares", 0.0, True),
    ("gradient", 1.0, False),
    ("gradient", 1.0, True),
]
ALPHA_W = 0.05

# Mean relative error ‖ŵ − w*‖/‖w*‖ over the 64 learners after 2000 steps (seeded data):
#   least squares  (ι=1 learned LSD, ι=1 exact LSD, ι=0 learned, ι=0 exact)
#     three_state: 0.073 0.050 0.117 0.077   (after 500: 0.13 0.09 0.21 0.14)
#     torus:       0.058 0.095 0.043 0.064   (after 500: 0.11 0.20 0.085 0.13)
#     dirichlet5:  0.365 0.306 0.296 0.259   (after 500: 0.63 0.62 0.53 0.50)
#   with baseline="b" (ι=1, learned LSD; same tolerances): three_state 0.052, torus 0.033,
#   dirichlet5 0.333 (after 500: 0.10, 0.069, 0.58).
# The estimate is a ratio of time averages: T^-1/2 predicts the ratio 0.5 from 500 to 2000
# steps, observed 0.49-0.58; we ask < 0.75. The mean over 64 learners has a relative standard
# error of ~5-10%: the tolerances are ~1.5x the observed. For scale: ‖nsg − kakade_npg‖/‖nsg‖ is
# 0.3-0.6 on these MDPs, so a wrong metric or a missing LSD term fails by far. The dirichlet5
# metric is ill conditioned (λ_min(F_sa)/tr F_sa = 2e-4), hence its larger errors. (On the torus
# the learned LSD beats the exact one: its errors are correlated with the sample's and act as a
# control variate.)
#   gradient (normalized LMS, α̃_w = 0.05; ι=1 learned, exact), per learner / population mean:
#     three_state: 0.174 / 0.135, 0.157 / 0.112   (after 500: 0.58, 0.54)
#     torus:       0.235 / 0.045, 0.236 / 0.039   (floor ∝ √α̃_w reached after ~500 steps)
# The population mean removes the noise floor and tests the fixed point G_ι⁻¹∇R. On dirichlet5
# the transient alone lasts ~tr G/(α̃_w λ_min G) = 1e5 steps (observed 0.97 → 0.92 in 4000
# steps): the inversion-free estimator needs a well-conditioned metric, so it is not run there.
LS_TOL = {
    ("three_state", 1.0, False): 0.11,
    ("three_state", 1.0, True): 0.08,
    ("three_state", 0.0, False): 0.18,
    ("three_state", 0.0, True): 0.12,
    ("torus", 1.0, False): 0.09,
    ("torus", 1.0, True): 0.14,
    ("torus", 0.0, False): 0.065,
    ("torus", 0.0, True): 0.10,
    ("dirichlet5", 1.0, False): 0.5,
    ("dirichlet5", 1.0, True): 0.45,
    ("dirichlet5", 0.0, False): 0.45,
    ("dirichlet5", 0.0, True): 0.4,
}
GRAD_TOL = {  # (per learner, population mean)
    "three_state": (0.27, 0.22),
    "torus": (0.33, 0.09),
}


@pytest.fixture(scope="module", params=["three_state", "torus", "dirichlet5"])
def runs(request):
    """Per (estimator, ι, exact LSD): mean angle, mean relative error ``[SLICES]`` and the
    relative error of the population-mean estimate (last slice)."""
    name = request.param
    P, R, feats, theta = make_case(name)
    policy = SigmoidPolicy(feats.shape[-1], population_shape=(N,), theta0=theta)
    td = rollout(P, R, feats, policy, T, seed=1)
    out = {}
    step = T // SLICES
    for est, iota, exact_lsd in RUNS:
        if est == "gradient" and name not in GRAD_TOL:
            continue
        loss = onehot_loss(
            policy,
            P,
            R,
            feats,
            exact_lsd=exact_lsd,
            estimator=est.removesuffix("_b"),
            baseline="b" if est.endswith("_b") else "mean",
            iota=iota,
            alpha_w=ALPHA_W,
            normalize_step=True,
        )
        ang, rel = [], []
        for k in range(SLICES):
            res = loss(td[..., k * step : (k + 1) * step])
            ang.append(res["angle_to_exact"].mean().item())
            rel.append(res["relative_error"].mean().item())
        ref = res["exact_natural_gradient"][0]
        pop_rel = ((res["nsg_estimate"].mean(0) - ref).norm() / ref.norm()).item()
        out[est, iota, exact_lsd] = (ang, rel, pop_rel)
        print(
            f"\n{name:>11s} {est:>13s} iota={iota} exact_lsd={exact_lsd!s:5}: "
            f"angle {[round(a, 2) for a in ang]} deg, rel. error {[round(r, 4) for r in rel]}, "
            f"population mean {pop_rel:.4f}"
        )
    return name, out


def test_converges_to_exact(runs):
    """Every estimator run on this MDP (the gradient estimator only where GRAD_TOL says it has
    left its transient, see above) converges to the exact G_ι⁻¹∇R."""
    name, out = runs
    expected = [r for r in RUNS if r[0] != "gradient" or name in GRAD_TOL]
    assert sorted(out) == sorted(expected)
    for run, (ang, rel, pop_rel) in out.items():
        est, iota, exact_lsd = run
        if est.startswith("least_squares"):
            assert rel[-1] < 0.75 * rel[0], (run, rel)
            assert ang[-1] < 0.75 * ang[0], (run, ang)
            assert rel[-1] < LS_TOL[name, iota, exact_lsd], (run, rel)
        else:
            per, mean = GRAD_TOL[name]
            assert rel[-1] < per, (run, rel)
            assert pop_rel < mean, (run, pop_rel)
            if name == "three_state":  # still in the transient: the error keeps decreasing
                assert rel[-1] < 0.5 * rel[0], (run, rel)


# ----- algebra ---------------------------------------------------------------------------------
def small_data(steps: int = 24, chains: int = 2):
    """3 learners × ``chains`` chains on the torus, each learner its own θ."""
    P, R, feats, theta0 = make_case("torus")
    theta = theta0 + 0.3 * torch.randn(3, 3, generator=torch.Generator().manual_seed(4))
    policy = SigmoidPolicy(3, population_shape=(3,), theta0=theta)
    flat = SigmoidPolicy(
        3, population_shape=(3 * chains,), theta0=theta.repeat_interleave(chains, 0)
    )
    td = rollout(P, R, feats, flat, steps, seed=5).reshape(3, chains, steps)
    return (P, R, feats), policy, td


def make_loss(policy, estimator: str, chains: int = 2, **kw) -> NSGLoss:
    kw = dict(dict(iota=0.5, beta=0.9, lam=0.5, alpha_w=0.05), **kw)
    return NSGLoss(policy, estimator=estimator, chain_shape=(chains,) if chains else (), **kw)


def state_of(loss: NSGLoss) -> dict[str, torch.Tensor]:
    return {k: v for k, v in loss.state_dict().items() if v.is_floating_point()}


ESTIMATORS = ["least_squares", "gradient"]


@pytest.mark.parametrize("estimator", [*ESTIMATORS, "least_squares_b"])
def test_batched_equals_stepwise(estimator):
    """Forgetting, λ > 0, ι = 0.5, chains: one slice of T steps == T slices of one step."""
    _, policy, td = small_data()
    kw = dict(normalize_step=True, baseline="b" if estimator.endswith("_b") else "mean")
    whole = make_loss(policy, estimator.removesuffix("_b"), **kw)
    steps = make_loss(policy, estimator.removesuffix("_b"), **kw)
    out = whole(td)
    for t in range(td.batch_size[-1]):
        last = steps(td[..., t : t + 1])
    for k, v in state_of(whole).items():
        if k == "upsilon":
            # X is singular here (3 pair differences of a 3-state MDP span 2 dims): υ is fixed
            # by the ridge only in the null direction, where rounding differences are amplified
            # by 1/ϱ. The baseline on the observed pairs, ρ = υᵀp, is what enters ŵ.
            x, xn = td["observation"], td["next", "observation"]
            p = torch.cat([x - xn, torch.ones(*x.shape[:-1], 1, dtype=DTYPE)], -1)
            rho = [torch.einsum("lctk,lk->lct", p, u) for u in (v, steps.upsilon)]
            torch.testing.assert_close(rho[0], rho[1], atol=1e-8, rtol=0)
            continue
        torch.testing.assert_close(v, state_of(steps)[k], atol=1e-10, rtol=0, msg=k)
    torch.testing.assert_close(out["nsg_estimate"], last["nsg_estimate"], atol=1e-10, rtol=0)
    assert torch.isfinite(out["nsg_estimate"]).all()


def test_least_squares_is_the_written_out_regression():
    """ŵ solves (Σ β^{T-1-t} φ_ι φ_ιᵀ) w = Σ β^{T-1-t} φ (r − R̂) with the final Ω and the
    forgotten mean R̂, the sums averaged over the chains (written out here)."""
    _, policy, td = small_data()
    loss = make_loss(policy, "least_squares")
    out = loss(td)
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])
    lsd = loss.lsd_critic.lsd(td["observation"])
    phi, phi_i = psi + lsd, psi + math.sqrt(0.5) * lsd
    r = td["next", "reward"].squeeze(-1)
    wt = 0.9 ** torch.arange(23, -1, -1, dtype=DTYPE)
    r_hat = (r * wt).sum(-1).mean(1) / wt.sum()
    A = torch.einsum("lctm,lctn,t->lmn", phi_i, phi_i, wt)
    b = torch.einsum("lctm,lct,t->lm", phi, (r - r_hat[:, None, None]), wt)
    torch.testing.assert_close(out["nsg_estimate"], torch.linalg.solve(A, b))
    torch.testing.assert_close(out["reward_estimate"], r_hat, atol=1e-12, rtol=0)
    torch.testing.assert_close(td["score"], psi, atol=0, rtol=0)


def test_least_squares_baseline_b_is_the_written_out_regression():
    """With ``baseline="b"``: ŵ = A⁻¹ Σ β^{T-1-t} φ (r − υᵀp), υ = (X + ϱI)⁻¹y the forgotten
    least-squares fit of r on p = [x(s) − x(s'); 1] pooled over the chains (written out)."""
    _, policy, td = small_data()
    loss = make_loss(policy, "least_squares", baseline="b")
    out = loss(td)
    psi = td["score"]
    lsd = loss.lsd_critic.lsd(td["observation"])
    phi, phi_i = psi + lsd, psi + math.sqrt(0.5) * lsd
    r = td["next", "reward"].squeeze(-1)
    wt = 0.9 ** torch.arange(23, -1, -1, dtype=DTYPE)
    x, xn = td["observation"], td["next", "observation"]
    p = torch.cat([x - xn, torch.ones(3, 2, 24, 1, dtype=DTYPE)], -1)
    X = torch.einsum("lctj,lctk,t->lk j".replace(" ", ""), p, p, wt) / 2
    y = torch.einsum("lctk,lct,t->lk", p, r, wt) / 2
    u = torch.linalg.solve(X + 1e-8 * torch.eye(4, dtype=DTYPE), y)
    torch.testing.assert_close(out["baseline_param"], u)
    rho = torch.einsum("lctk,lk->lct", p, u)
    A = torch.einsum("lctm,lctn,t->lmn", phi_i, phi_i, wt)
    b = torch.einsum("lctm,lct,t->lm", phi, r - rho, wt)
    torch.testing.assert_close(out["nsg_estimate"], torch.linalg.solve(A, b))


def test_gradient_is_the_written_out_recursion():
    """The inversion-free recursion of the module docstring, written out for one chain per
    learner with the critic's Ω_t after each step (fixed α_w)."""
    _, policy, td = small_data(chains=1)
    td = td[:, 0]
    loss = make_loss(policy, "gradient", chains=0)
    loss(td)
    critic = LSDCritic(3, 3, lam=0.5, beta=0.9, population_shape=(3,))
    w = torch.zeros(3, 3, dtype=DTYPE)
    r_sum = torch.zeros(3, dtype=DTYPE)
    k = math.sqrt(0.5)
    for t in range(24):
        om = critic.update(td[:, t : t + 1])
        x = td["observation"][:, t]
        lsd = (x.unsqueeze(-2) @ om).squeeze(-2)
        phi_i = td["score"][:, t] + k * lsd
        c = td["next", "reward"][:, t, 0] - (r_sum / t if t else 0.0)
        w = 0.9 * w
        delta = c - (phi_i * w).sum(-1)
        w = w + 0.05 * (delta[:, None] * phi_i + (1 - k) * lsd * c[:, None])
        r_sum = r_sum + td["next", "reward"][:, t, 0]
    torch.testing.assert_close(loss.w, w, atol=1e-12, rtol=0)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_population_of_one_equals_single_learner(estimator):
    _, policy, td = small_data(chains=1)
    td = td[:, 0]
    full = make_loss(policy, estimator, chains=0)
    full(td)
    for i in range(3):
        theta = policy.theta[i].detach()
        single = make_loss(SigmoidPolicy(3, theta0=theta), estimator, chains=0)
        one = make_loss(SigmoidPolicy(3, population_shape=(1,), theta0=theta[None]), estimator, 0)
        a, b = single(td[i])["nsg_estimate"], one(td[i : i + 1])["nsg_estimate"]
        torch.testing.assert_close(a, full.estimate()[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(b[0], a, atol=1e-12, rtol=0)


def test_loss_gradient_is_minus_estimate_and_sgd_step():
    _, policy, td = small_data()
    out = make_loss(policy, "least_squares")(td)
    theta0 = policy.theta.detach().clone()
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)
    opt.zero_grad()
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["nsg_estimate"], atol=0, rtol=0)
    opt.step()
    torch.testing.assert_close(policy.theta.detach(), theta0 + 0.05 * out["nsg_estimate"])
    torch.testing.assert_close(out["nsg_norm"], out["nsg_estimate"].norm(dim=-1))
    assert "angle_to_exact" not in out.keys()


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_update_false_and_state_dict_resume(estimator):
    _, policy, td = small_data()
    ref = make_loss(policy, estimator)
    ref(td)
    first = make_loss(policy, estimator)
    first(td[..., :10])
    before = {k: v.clone() for k, v in first.state_dict().items()}
    first(td[..., 10:], update=False)
    for k, v in first.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0, msg=k)
    resumed = make_loss(policy, estimator)
    resumed.load_state_dict(first.state_dict())
    out = resumed(td[..., 10:])
    torch.testing.assert_close(out["nsg_estimate"], ref.estimate(), atol=1e-10, rtol=0)


def test_exact_reference_follows_the_policy():
    (P, R, feats), policy, td = small_data()
    loss = make_loss(policy, "least_squares", iota=1.0)
    loss.set_exact_reference(P, R, feats)
    out = loss(td)
    with torch.no_grad():
        nsg = analyze(P, R, *policy.table(feats))["nsg"]
    torch.testing.assert_close(out["exact_natural_gradient"], nsg, atol=1e-12, rtol=1e-10)
    cos = torch.nn.functional.cosine_similarity(out["nsg_estimate"], nsg, dim=-1)
    torch.testing.assert_close(out["angle_to_exact"], torch.rad2deg(torch.arccos(cos)))
    with torch.no_grad():
        policy.theta.add_(1.0)
    moved = loss(td, update=False)["exact_natural_gradient"]
    assert (moved - nsg).abs().max() > 1e-3


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_fault_is_contained_to_one_learner(estimator):
    _, policy, td = small_data()
    ref = make_loss(policy, estimator)
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make_loss(policy, estimator)
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(out["nsg_estimate"][[0, 2]], ref.estimate()[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


# ----- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(estimator="newton"), "estimator"),
        (dict(baseline="optimal"), "baseline"),
        (dict(baseline="b", estimator="gradient"), "baseline"),
        (dict(ridge=-1.0), "ridge"),
        (dict(iota=1.5), "iota"),
        (dict(iota=-0.1), "iota"),
        (dict(beta=1.5), "beta"),
        (dict(alpha_w=0.0), "alpha_w"),
        (dict(mean_forgetting=0.0), "mean_forgetting"),
        (dict(rcond=0.0), "rcond"),
        (dict(rcond=1.0), "rcond"),
        (dict(lam=1.0), "lam"),
        (dict(lsd_beta=1.5), "beta"),
        (dict(sign="minus"), "sign"),
        (dict(normalize_step=1), "normalize_step"),
        (dict(train_critic="yes"), "train_critic"),
        (dict(chain_shape=(0,)), "chain_shape"),
        (dict(chain_shape="x"), "chain_shape"),
        (dict(P=torch.ones(3, 2, 3) / 3), "P"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(3, population_shape=(2,))
    with pytest.raises(ValueError, match=f"^{field}"):
        NSGLoss(policy, **kwargs)


def test_bad_critic_and_data():
    policy = SigmoidPolicy(3, population_shape=(2,))
    with pytest.raises(ValueError, match=r"^actor_network"):
        NSGLoss(torch.nn.Linear(3, 2))
    with pytest.raises(ValueError, match=r"^lsd_critic: population"):
        NSGLoss(policy, LSDCritic(3, 3, population_shape=(3,)))
    with pytest.raises(ValueError, match=r"^lsd_critic: n_params"):
        NSGLoss(policy, LSDCritic(3, 4, population_shape=(2,)))
    with pytest.raises(ValueError, match=r"^lsd_critic: expected"):
        NSGLoss(policy, torch.nn.Linear(3, 2))
    P, R, feats, _ = make_case("torus")
    with pytest.raises(ValueError, match=r"^features"):
        NSGLoss(policy).set_exact_reference(P, R, torch.zeros(3, 4, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^tensordict"):
        NSGLoss(policy)(rollout(P, R, feats, SigmoidPolicy(3, population_shape=(3,)), 5, 0))
    td = rollout(P, R, feats, policy, 5, 0)
    with pytest.raises(ValueError, match=r"^reward: key"):
        NSGLoss(policy)(td.exclude(("next", "reward")))
    with pytest.raises(ValueError, match=r"^lsd_observation: key"):
        loss = NSGLoss(policy)
        loss.set_keys(lsd_observation="missing")
        loss(td)


def test_driven_by_collector_with_default_critic():
    """``Collector`` on ``FiniteMDPEnv`` (one learner, 32 chains = ``chain_shape``), the default
    LSD critic on the policy's features (Gaussian 3×3 on the torus: invertible, so they can
    represent ∇ln d): consecutive batches equal their concatenation, and the estimate points to
    the NSG. Observed 0.30° after 32 × 1000 transitions; the population test gives 2.6° per
    2000-step chain, and 16× the data divides that by ~4: ~0.65° expected, tolerance 1.5°."""
    from stream_helpers import drive_by_collector

    from torchrl_nsg.envs import FiniteMDPEnv

    mdp = torus(3, generator=torch.Generator().manual_seed(0))
    policy = SigmoidPolicy(3, theta0=mdp.theta0)
    chains, steps, batches = 32, 250, 4
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[chains], seed=11)
    kw = dict(chain_shape=(chains,), P=mdp.P, R=mdp.R, features=mdp.features)
    _, out, _, ref = drive_by_collector(
        env, policy, lambda: NSGLoss(policy, **kw), chains=chains, steps=steps, batches=batches
    )
    torch.testing.assert_close(out["nsg_estimate"], ref["nsg_estimate"], atol=1e-10, rtol=0)
    print(f"\ncollector angle {out['angle_to_exact'].item():.2f} deg")
    assert out["angle_to_exact"].item() < 1.5
