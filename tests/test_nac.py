"""NAC (Peters et al. 2003; LSTD-Q(λ)) against the exact LSTD-Q fixed point and Kakade's NPG.

Exact targets for a fixed sigmoid policy whose features span the states (one-hot, or the two
random n-dim vectors of the two-state task): the joint features [ψ; φ] represent Q_γ, which is
then the TD(λ) fixed point for every λ, so ŵ → F̄_a⁺∇^γR (∇^γR = ``discounted(...)
["biased_gradient"]``, eq 2.10) and v̂ᵀφ → V_γ; with redundant features (n > |S|) Ā is singular
and the pseudo-inverse picks the minimum-norm [ŵ; v̂], whose ŵ is F̄_a⁺∇^γR. The exact LSTD-Q
matrix Ā is also built from P and checked against that closed form.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from stream_helpers import small_slice
from tensordict import TensorDict
from test_value_critic import DTYPE, GAMMA, L, S, assert_same_state, population_rollout

from torchrl_nsg.envs.generators import kakade_two_state
from torchrl_nsg.exact import analyze, average_reward, discounted
from torchrl_nsg.modules import SigmoidPolicy, SoftmaxPolicy
from torchrl_nsg.objectives.nac import DEFAULT_NAC_RCOND, NACLoss, _pinv_solve

N_RED = 100  # dimension of the redundant features (the thesis's largest, figs 3.4/3.5)
#: numpy.linalg.pinv's default relative cutoff (a machine-epsilon cutoff)
EPS_RCOND = 1e-15


# ----- exact references ---------------------------------------------------------------------
def exact_lstdq(P, R, pi, score, feats, gamma):
    """λ = 0 LSTD-Q fixed point from the model: ``(Ā [..., D, D], b̄ [..., D])`` with
    Ā = Σ dπp x(x − γx̃')ᵀ, b̄ = Σ dπ x r̄, x(s, a) = [ψ(s, a); φ(s)], x̃(s') = [0; φ(s')]."""
    an = analyze(P, R, pi, score, natural=())
    dpi = an["stationary"].unsqueeze(-1) * pi  # [..., S, A]
    phi = feats.unsqueeze(-2).expand(*score.shape[:-1], feats.shape[-1])
    x = torch.cat([score, phi], -1)  # [..., S, A, D]
    d = score.shape[-1]
    nxt = torch.cat([torch.zeros_like(feats[..., :1, :d]).expand(*feats.shape[:-1], d), feats], -1)
    ex_next = torch.einsum("...sat,...tk->...sak", P, nxt)  # E[x̃(s') | s, a]
    A = torch.einsum("...sa,...sai,...saj->...ij", dpi, x, x - gamma * ex_next)
    rbar = (P * R).sum(-1)
    b = torch.einsum("...sa,...sai,...sa->...i", dpi, x, rbar)
    return A, b, an["fisher_action"]


def redundant_two_state(n_learners: int, n: int, seed: int):
    """Kakade's MDP with random normalized features φ(s_i) ∈ R^n (Table 3.3 setting), one
    feature table per learner, and the minimum-norm θ0 with logits θ0ᵀφ(s) = (1.4, −2.2)."""
    mdp = kakade_two_state()
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(n_learners, 2, n, generator=g, dtype=DTYPE)
    feats = feats / feats.norm(dim=-1, keepdim=True)
    logits = mdp.theta0.expand(n_learners, 2).unsqueeze(-1)
    theta0 = (torch.linalg.pinv(feats) @ logits).squeeze(-1)
    return mdp, feats, theta0


def simulate(policy, mdp, feats, state, steps: int) -> tuple[TensorDict, torch.Tensor]:
    """Roll Kakade's deterministic MDP forward with the current policy: ``(slice [L, C, steps],
    final states [L, C])``; actions from the global RNG (0 = self, 1 = cross)."""
    Ln = feats.shape[0]
    rows = torch.arange(Ln)[:, None]
    obs, act, rew, nxt = [], [], [], []
    with torch.no_grad():
        for _ in range(steps):
            f = feats[rows, state]
            a = (torch.rand(state.shape, dtype=DTYPE) >= policy.probs(f)[..., 0]).long()
            s2 = torch.where(a == 0, state, 1 - state)
            rew.append(mdp.R[state, a, s2])
            obs.append(f)
            act.append(a)
            nxt.append(feats[rows, s2])
            state = s2
    td = TensorDict(
        {
            "observation": torch.stack(obs, 2),
            "action": torch.stack(act, 2),
            ("next", "reward"): torch.stack(rew, 2).unsqueeze(-1),
            ("next", "observation"): torch.stack(nxt, 2),
        },
        batch_size=[Ln, state.shape[1], steps],
    )
    return td, state


# ----- convergence for a fixed policy ----------------------------------------------------------
@pytest.fixture(scope="module")
def onehot_data():
    from test_value_critic import dirichlet_mdps

    policy, exact, td = population_rollout(0, 128, 1000)
    P, R = dirichlet_mdps(L, S, 0)
    feats = torch.eye(S, dtype=DTYPE)
    with torch.no_grad():
        pi, score = policy.table(feats)
    A, b, Fa = exact_lstdq(P, R, pi, score, feats, GAMMA)
    w_star = torch.linalg.solve(Fa, exact["biased_gradient"])
    return policy, exact, td, (A, b), w_star


def test_exact_fixed_point_is_kakade_npg_of_biased_gradient(onehot_data):
    """The closed-form claim of the module docstring, on the model: Ā⁻¹b̄ = [F̄_a⁻¹∇^γR; V_γ]."""
    _, exact, _, (A, b), w_star = onehot_data
    x = torch.linalg.solve(A, b)
    torch.testing.assert_close(x[..., :S], w_star, atol=1e-10, rtol=0)
    torch.testing.assert_close(x[..., S:], exact["value"], atol=1e-10, rtol=0)


# Observed (seeds 0-4, 3 learners, |w*| ≤ 2.5, |V_γ| ≤ 3.5, 128 chains × 1000 steps = 128k
# transitions per learner): max error of ŵ ≤ 0.024 (λ = 0) and ≤ 0.028 (λ = 0.6), of v̂ ≤ 0.018
# (the NTD least-squares estimator with the *exact* V had 0.024 at the same length). Tolerances
# ~2x the worst; a wrong fixed point (missing γ, off-by-one reward, dropping the value block)
# moves ŵ by O(1).
@pytest.mark.parametrize(("lam", "tol_w"), [(0.0, 0.05), (0.6, 0.06)])
def test_fixed_policy_converges_to_kakade_npg(onehot_data, lam, tol_w):
    policy, exact, td, _, w_star = onehot_data
    loss = NACLoss(policy, gamma=GAMMA, lam=lam, update_every=td.batch_size[-1])
    out = loss(td)
    assert out["n_updates"].tolist() == [1] * L
    err_w = (out["npg_estimate"] - w_star).abs().max().item()
    err_v = (out["value_weights"] - exact["value"]).abs().max().item()
    assert err_w < tol_w, err_w
    assert err_v < 0.04, err_v
    assert out["rank"].tolist() == [2 * S] * L


@pytest.fixture(scope="module")
def redundant_data():
    """Two learners with their own random 100-dim features, fixed at θ0; 4 chains × 3000 steps
    (the rounding noise in A grows with the number of accumulated steps: ~5e-16·σ_max after 400,
    ~4e-15·σ_max after 3000)."""
    mdp, feats, theta0 = redundant_two_state(2, N_RED, seed=3)
    policy = SigmoidPolicy(N_RED, population_shape=(2,), theta0=theta0)
    with torch.no_grad():
        pi, score = policy.table(feats)
    P = mdp.P.expand(2, *mdp.P.shape)
    R = mdp.R.expand(2, *mdp.R.shape)
    A, b, Fa = exact_lstdq(P, R, pi, score, feats, 0.9)
    exact = discounted(P, R, pi, score, 0.9)
    w_star = (
        torch.linalg.pinv(Fa, rtol=1e-10, hermitian=True) @ exact["biased_gradient"][..., None]
    )[..., 0]
    torch.manual_seed(11)
    td, _ = simulate(policy, mdp, feats, torch.zeros(2, 4, dtype=torch.long), 3000)
    return policy, feats, exact, (A, b), w_star, td


def test_redundant_exact_fixed_point(redundant_data):
    """n = 100: Ā has rank 4 (ψ and φ each span the two feature vectors) and its minimum-norm
    solution is [F̄_a⁺∇^γR; v] with vᵀφ(s) = V_γ(s)."""
    _, feats, exact, (A, b), w_star, _ = redundant_data
    x, rank = _pinv_solve(A, b, DEFAULT_NAC_RCOND)
    assert rank.tolist() == [4, 4]
    torch.testing.assert_close(x[..., :N_RED], w_star, atol=1e-9, rtol=0)
    v_s = torch.einsum("lsn,ln->ls", feats, x[..., N_RED:])
    torch.testing.assert_close(v_s, exact["value"], atol=1e-9, rtol=0)


def test_redundant_estimate_and_cutoff(redundant_data):
    """Sampled statistics at n = 100: with the 1e-10 cutoff the numerical rank is the exact 4
    and ŵ is F̄_a⁺∇^γR; numpy's machine-epsilon cutoff (1e-15) on the very same
    statistics lets rounding noise through (rank ≫ 4) and ŵ leaves the minimum-norm solution."""
    policy, _, _, _, w_star, td = redundant_data
    loss = NACLoss(policy, gamma=0.9, update_every=td.batch_size[-1])
    out = loss(td)
    assert out["rank"].tolist() == [4, 4]
    # No sampling error here: the MDP is deterministic, so every sampled transition satisfies the
    # Bellman equation of Q_γ exactly, the sample LSTD-Q equations are consistent with the exact
    # ones and (same 4-dim row space) have the same minimum-norm solution once all four (s, a)
    # pairs are visited. Observed max error ≤ 3e-14 (feature seeds 3-7, ‖w*‖ ≈ 1.6).
    err = (out["npg_estimate"] - w_star).abs().max().item()
    assert err < 1e-9, err
    x_eps, rank_eps = _pinv_solve(loss.A, loss.b, EPS_RCOND)
    assert (rank_eps > 30).all(), rank_eps
    err_eps = (x_eps[..., :N_RED] - out["npg_estimate"]).norm(dim=-1)
    # observed (seeds 3-7): rank 73-80, ‖Δŵ‖ = 12-18 (noise singular values ~1e-15·σ_max
    # inverted)
    assert (err_eps > 1.0).all(), err_eps


def test_redundant_features_learn():
    """Table 3.3 setting at n = 100 (γ = .9, β = .999, λ = 0): NAC with the 1e-10 cutoff moves
    the average reward up from R(θ0) = 0.694 within 3000 steps (observed 1.05-1.10 with 4 chains
    per learner, α_θ = 0.05 every 50 steps; the thesis's α_θ = .001 per step moves as far in
    ~20k steps; seeds 0-3: 1.06-1.14), keeping the numerical rank at the exact 4."""
    mdp, feats, theta0 = redundant_two_state(2, N_RED, seed=0)
    policy = SigmoidPolicy(N_RED, population_shape=(2,), theta0=theta0)
    loss = NACLoss(policy, gamma=0.9, beta=0.999, update_every=50)
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)

    def reward() -> torch.Tensor:
        with torch.no_grad():
            return average_reward(mdp.P, mdp.R, policy.table(feats)[0])

    r0 = reward()
    torch.testing.assert_close(r0, torch.full((2,), 0.6936, dtype=DTYPE), atol=1e-4, rtol=0)
    torch.manual_seed(0)
    state = torch.zeros(2, 4, dtype=torch.long)
    for _ in range(60):
        td, state = simulate(policy, mdp, feats, state, 50)
        out = loss(td)
        assert out["updated"].all()
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
        assert out["rank"].tolist() == [4, 4]
    assert (reward() > r0 + 0.25).all(), reward()


ANGLE = math.pi / 180  # Table 3.3's ε


def test_machine_epsilon_cutoff_stops_learning():
    """The fault of docs/design.md#nac-pseudo-inverse-cutoff, reproduced at n = 100 with Peters'
    angle criterion (Table 3.3:
    ε = π/180, β = .999, λ = 0; one chain per learner, a candidate every 20 steps, α_θ = 0.02;
    2000 steps). With the 1e-10 cutoff the rank stays 4, most candidates pass and R rises; with
    numpy's 1e-15 the accumulated rounding noise is inverted (rank ~100), ŵ's direction jumps and
    few candidates pass. Observed (seeds 0-3, 2 learners each): 1e-10 passes 83-88 of 100 with
    R = 0.98-0.99; 1e-15 passes 12-21 with R = 0.77-0.82 (its passes come early, before the noise
    has grown above 1e-15·σ_max)."""
    results = {}
    for rcond in (DEFAULT_NAC_RCOND, EPS_RCOND):
        mdp, feats, theta0 = redundant_two_state(2, N_RED, seed=0)
        policy = SigmoidPolicy(N_RED, population_shape=(2,), theta0=theta0)
        loss = NACLoss(policy, gamma=0.9, beta=0.999, update_every=20, rcond=rcond, angle=ANGLE)
        opt = torch.optim.SGD(policy.parameters(), lr=0.02)
        torch.manual_seed(0)
        state = torch.zeros(2, 1, dtype=torch.long)
        passed = torch.zeros(2, dtype=torch.long)
        for _ in range(100):
            td, state = simulate(policy, mdp, feats, state, 20)
            out = loss(td)
            passed += out["n_updates"]
            opt.zero_grad()
            out["loss_actor"].backward()
            opt.step()
        with torch.no_grad():
            r = average_reward(mdp.P, mdp.R, policy.table(feats)[0])
        results[rcond] = (passed, r, out["rank"])
    passed, r, rank = results[DEFAULT_NAC_RCOND]
    assert rank.tolist() == [4, 4]
    assert (passed >= 70).all(), passed
    assert (r > 0.6936 + 0.2).all(), r
    passed_eps, r_eps, rank_eps = results[EPS_RCOND]
    assert (rank_eps > 50).all(), rank_eps
    assert (passed_eps <= 40).all(), passed_eps
    assert (r_eps < r - 0.1).all(), (r_eps, r)


# ----- streaming, populations, optimizer interaction ------------------------------------------
def with_done(td, every: int = 7):
    """Add ``("next", "done")`` set at a few (learner, chain, t) places."""
    td = td.clone()
    done = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
    done[0, 1, 4] = done[1, 0, 9] = done[2, 2, 20] = done[0, 0, 21] = True
    td["next", "done"] = done
    td["next", "terminated"] = done.clone()
    return td


VARIANTS = {
    "every_3": dict(lam=0.6, beta=0.95, update_every=3),
    "every_3_done": dict(lam=0.6, beta=0.95, update_every=3, done=True),
    "done_only": dict(lam=0.6, beta=0.9, update_every=None, done=True),
    "every_2_angle": dict(lam=0.6, beta=0.95, update_every=2, angle=0.2),
}


def make(policy, name):
    kw = dict(VARIANTS[name])
    kw.pop("done", None)
    return NACLoss(policy, gamma=GAMMA, **kw)


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_batched_equals_stepwise(name):
    """Same statistics, same last ŵ, and the slice's Σ_updates ŵ equals the sum of the per-step
    directions (the actor is held fixed)."""
    policy, _, td = small_slice()
    if VARIANTS[name].get("done"):
        td = with_done(td)
    whole, steps = make(policy, name), make(policy, name)
    out = whole(td)
    total = torch.zeros_like(out["direction"])
    count = torch.zeros_like(out["n_updates"])
    for t in range(td.batch_size[-1]):
        o = steps(td[..., t : t + 1])
        total += o["direction"]
        count += o["n_updates"]
    assert_same_state(whole, steps, atol=1e-10)
    torch.testing.assert_close(out["direction"], total, atol=1e-10, rtol=0)
    assert torch.equal(out["n_updates"], count)
    assert (count > 0).all()
    if name == "done_only":
        assert out["n_updates"].tolist() == [2, 1, 1]  # learner 0 has two episode ends


def test_done_resets_trace_and_terminated_drops_bootstrap():
    policy, _, td = small_slice(steps=6)
    td = td.clone()
    done = torch.zeros(*td.batch_size, 1, dtype=torch.bool)
    done[..., 2, :] = True
    td["next", "done"] = done
    td["next", "terminated"] = done.clone()
    loss = NACLoss(policy, gamma=GAMMA, lam=0.7, update_every=None)
    loss(td[..., :3])
    assert (loss.z == 0).all()
    # the step-2 increment of A has no γφ(s') term: compare with a loop by hand
    with torch.no_grad():
        psi = policy.score(td["observation"], td["action"])
    x = torch.cat([psi, td["observation"]], -1)[..., :3, :]
    nxt = torch.cat([torch.zeros_like(psi), td["next", "observation"]], -1)[..., :3, :]
    z = torch.zeros_like(x[..., 0, :])
    A = torch.zeros_like(loss.A)
    for t in range(3):
        z = GAMMA * 0.7 * z + x[..., t, :]
        g = 0.0 if t == 2 else GAMMA
        A = A + torch.einsum("lci,lcj->lij", z, x[..., t, :] - g * nxt[..., t, :]) / z.shape[1]
    torch.testing.assert_close(loss.A, A, atol=1e-12, rtol=0)


def test_angle_criterion():
    """A candidate passes iff ∠(ŵ, ŵ of the previous candidate) ≤ ε; the first never does."""
    policy, _, td = small_slice(steps=12)
    ref = NACLoss(policy, gamma=GAMMA, update_every=2)
    ws = [ref(td[..., 2 * k : 2 * k + 2])["npg_estimate"] for k in range(6)]
    cos = torch.stack([torch.cosine_similarity(a, b, dim=-1) for a, b in itertools.pairwise(ws)])
    eps = 0.5 * (torch.acos(cos.clamp(-1, 1)).median().item())
    loss = NACLoss(policy, gamma=GAMMA, update_every=2, angle=eps)
    counts = torch.stack([loss(td[..., 2 * k : 2 * k + 2])["n_updates"] for k in range(6)])
    assert counts[0].tolist() == [0] * L
    expect = (cos >= math.cos(eps)).long()
    assert torch.equal(counts[1:], expect)
    assert 0 < int(expect.sum()) < expect.numel()  # both outcomes occur
    torch.testing.assert_close(loss.x, ref.x, atol=0, rtol=0)  # ŵ is solved at every candidate


def test_population_of_one_equals_single_learner():
    policy, _, td = small_slice()
    for i in range(L):
        single = SigmoidPolicy(S, theta0=policy.theta[i].detach())
        one = SigmoidPolicy(S, population_shape=(1,), theta0=policy.theta[i : i + 1].detach())
        full, a, b = make(policy, "every_3"), make(single, "every_3"), make(one, "every_3")
        full(td)
        oa = a(td[i])
        ob = b(td[i : i + 1])
        torch.testing.assert_close(a.A, full.A[i], atol=1e-12, rtol=0)
        torch.testing.assert_close(oa["npg_estimate"], full.x[i, :S], atol=1e-10, rtol=0)
        torch.testing.assert_close(ob["npg_estimate"][0], oa["npg_estimate"], atol=1e-12, rtol=0)
        assert oa["npg_estimate"].shape == (S,)


def test_loss_gradient_and_sgd_between_updates():
    """On an update step grad θ = −ŵ (SGD: θ + αŵ); between updates loss_actor = 0·θ, so the
    gradient is exactly zero and plain SGD leaves θ unchanged."""
    policy, _, td = small_slice(steps=5)
    loss = NACLoss(policy, gamma=GAMMA, update_every=5)
    opt = torch.optim.SGD(policy.parameters(), lr=0.05)
    theta0 = policy.theta.detach().clone()
    for t in range(4):
        out = loss(td[..., t : t + 1])
        assert not out["updated"].any()
        opt.zero_grad()
        out["loss_actor"].backward()
        assert (policy.theta.grad == 0).all()
        opt.step()
    assert torch.equal(policy.theta.detach(), theta0)
    out = loss(td[..., 4:5])
    assert out["updated"].all()
    opt.zero_grad()
    out["loss_actor"].backward()
    torch.testing.assert_close(policy.theta.grad, -out["npg_estimate"], atol=0, rtol=0)
    opt.step()
    torch.testing.assert_close(policy.theta.detach(), theta0 + 0.05 * out["npg_estimate"])
    torch.testing.assert_close(out["npg_norm"], out["npg_estimate"].norm(dim=-1))


def test_update_false_and_state_dict_resume():
    policy, _, td = small_slice()
    ref = make(policy, "every_3")
    ref(td)
    first = make(policy, "every_3")
    first(td[..., :13])
    before = {k: v.clone() for k, v in first.state_dict().items()}
    out = first(td[..., 13:], update=False)
    for k, v in first.state_dict().items():
        torch.testing.assert_close(v, before[k], atol=0, rtol=0)
    assert not out["updated"].any()
    first(TensorDict({}, batch_size=[]), update=False)  # no data needed
    resumed = make(policy, "every_3")
    resumed.load_state_dict(first.state_dict())
    resumed(td[..., 13:])
    assert_same_state(ref, resumed)


def test_fault_is_contained_to_one_learner():
    policy, _, td = small_slice(steps=9)
    ref = make(policy, "every_3")
    ref(td)
    bad = td.clone()
    bad["next", "reward"][1, 0, 3] = float("nan")
    loss = make(policy, "every_3")
    out = loss(bad)
    assert out["diverged"].tolist() == [False, True, False]
    torch.testing.assert_close(loss.x[[0, 2]], ref.x[[0, 2]], atol=0, rtol=0)
    policy.theta.grad = None
    out["loss_actor"].backward()
    assert torch.isfinite(policy.theta.grad).all()
    assert (policy.theta.grad[1] == 0).all()


def test_driven_by_collector():
    """``Collector`` + ``train_online`` on Kakade's two-state MDP (one-hot features, 16 chains,
    T = 10, one update per batch): R rises from 0.694 (observed over 4 seeds after 40 batches:
    1.0 — the self-loop on s1, fig 3.2's plateau, where this large α_θ can land — or 2, the
    optimum)."""
    from torchrl.collectors import Collector

    from torchrl_nsg.envs import FiniteMDPEnv
    from torchrl_nsg.training import train_online

    mdp = kakade_two_state()
    policy = SigmoidPolicy(mdp.n_features, theta0=mdp.theta0)
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[16], seed=5)
    collector = Collector(
        env, policy, frames_per_batch=160, total_frames=-1, auto_register_policy_transforms=False
    )
    loss = NACLoss(policy, gamma=0.9, beta=0.99, update_every=10)
    opt = torch.optim.SGD(policy.parameters(), lr=0.2)
    torch.manual_seed(0)
    try:
        out = train_online(loss, opt, steps=40, data=collector, record=("n_updates", "rank"))
    finally:
        collector.shutdown()
    assert (out["n_updates"] == 1).all()
    with torch.no_grad():
        r = average_reward(mdp.P, mdp.R, policy.table(mdp.features)[0]).item()
    assert r > 0.6936 + 0.25, r


# ----- argument checks -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(lam=1.2), "lam"),
        (dict(beta=1.5), "beta"),
        (dict(beta=-0.5), "beta"),
        (dict(update_every=0), "update_every"),
        (dict(update_every=2.5), "update_every"),
        (dict(update_every=True), "update_every"),
        (dict(update_every=None, update_at_done=False), "update_every"),
        (dict(rcond=0.0), "rcond"),
        (dict(rcond=1.0), "rcond"),
        (dict(rcond=math.nan), "rcond"),
        (dict(angle=0.0), "angle"),
        (dict(angle=4.0), "angle"),
    ],
)
def test_bad_arguments(kwargs, field):
    policy = SigmoidPolicy(S, population_shape=(L,))
    with pytest.raises(ValueError, match=f"^{field}"):
        NACLoss(policy, **kwargs)


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"^actor_network"):
        NACLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"^feature_map"):
        NACLoss(SoftmaxPolicy(2, 3))  # per-action features: the value part needs a feature map
    with pytest.raises(ValueError, match=r"^feature_map"):
        NACLoss(SoftmaxPolicy(2, 3), feature_map="rbf")
    policy, _, td = small_slice(steps=4)
    loss = NACLoss(policy, update_every=None)
    with pytest.raises(ValueError, match=r"done"):
        loss(td.exclude(("next", "done")))  # no done key: no update would ever happen
    with pytest.raises(ValueError, match=r"^tensordict"):
        NACLoss(policy)(td[0, 0])  # no population dim


def test_set_keys():
    """Renamed entries via ``set_keys`` give the same statistics as the default keys."""
    policy, _, td = small_slice(steps=10)
    ref = make(policy, "every_3")
    ref(td)
    renamed = td.rename_key_("observation", "phi").rename_key_(("next", "observation"), "phi2")
    loss = make(policy, "every_3")
    loss.set_keys(observation="phi", next_observation="phi2")
    loss(renamed)
    torch.testing.assert_close(loss.A, ref.A, atol=0, rtol=0)
    torch.testing.assert_close(loss.x, ref.x, atol=0, rtol=0)
    with pytest.raises(ValueError):
        loss.set_keys(nonsense="x")
