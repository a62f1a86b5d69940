"""The thesis MDPs as tensors (``torchrl_nsg.envs.generators``): closed-form values, structure,
the γ-trap threshold, seeding, batching and argument checks."""

from __future__ import annotations

import math

import pytest
import torch
from exact_helpers import DTYPE, sigmoid_pi, sigmoid_score

from torchrl_nsg._validation import check_transition_tensor
from torchrl_nsg.envs.generators import (
    FiniteMDP,
    gamma_trap_three_state,
    kakade_two_state,
    make_mdp,
    random_mdp,
    three_state,
    torus,
)
from torchrl_nsg.exact import (
    analyze,
    average_reward,
    discounted,
    is_ergodic,
    optimal_gain,
    reward_range,
)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _assert_stochastic(P: torch.Tensor) -> None:
    assert P.dtype == DTYPE
    assert (P >= 0).all()
    # rows are sums of a handful of float64 terms: rounding level
    assert (P.sum(-1) - 1).abs().max() < 1e-14


# --------------------------------------------------------------------------------------------
# fixed MDPs with closed forms
# --------------------------------------------------------------------------------------------


def test_kakade_two_state_closed_form():
    m = kakade_two_state()
    _assert_stochastic(m.P)
    check_transition_tensor("P", m.P)
    assert m.theta0.tolist() == [1.4, -2.2]
    out = analyze(m.P, m.R, sigmoid_pi(m.features, m.theta0), sigmoid_score(m.features, m.theta0))
    # two-state chain: leave s1 w.p. 1 - σ(1.4), leave s2 w.p. 1 - σ(-2.2)
    p1, p2 = 1 / (1 + math.exp(-1.4)), 1 / (1 + math.exp(2.2))
    leave1, leave2 = 1 - p1, 1 - p2
    d1 = leave2 / (leave1 + leave2)
    R0 = d1 * p1 * 1.0 + (1 - d1) * p2 * 2.0
    d = out["stationary"]
    # a few float64 operations on O(1) numbers on either side: 1e-14 is tens of ulps
    assert abs(d[0].item() - d1) < 1e-14 and abs(d[1].item() - (1 - d1)) < 1e-14
    assert abs(out["average_reward"].item() - R0) < 1e-14
    # docs/design.md#kakade-two-state-mdp: θ0 makes the reward-2 state rare, d ≈ (0.82, 0.18)
    assert abs(d[0].item() - 0.82) < 5e-3
    assert abs(R0 - 0.693611) < 1e-6
    # range (0, 2), the optimum has θ1 small and θ2 large
    lo, hi = reward_range(m.P, m.R)
    assert lo.item() == pytest.approx(0.0, abs=1e-15)
    assert hi.item() == pytest.approx(2.0, abs=1e-15)
    assert (m.info["reward_min"], m.info["reward_max"]) == (0.0, 2.0)
    theta_opt = torch.tensor([-20.0, 20.0], dtype=DTYPE)
    assert average_reward(m.P, m.R, sigmoid_pi(m.features, theta_opt)) > 2 - 1e-8


def test_three_state_at_zero():
    m = three_state()
    _assert_stochastic(m.P)
    check_transition_tensor("P", m.P)
    assert m.features.tolist() == [[1.0, 0.1], [1.0, 1.0], [1.0, 10.0]]
    theta = torch.zeros(2, dtype=DTYPE)
    out = analyze(m.P, m.R, sigmoid_pi(m.features, theta), sigmoid_score(m.features, theta))
    ref = torch.tensor([16.0, 11.0, 8.0], dtype=DTYPE) / 35
    assert (out["stationary"] - ref).abs().max() < 1e-14
    assert abs(out["average_reward"].item() - 32 / 35) < 1e-14
    # rewards belong to states: r(s, a, s') = r(s)
    assert (m.R == torch.tensor([1.0, 0.0, 2.0], dtype=DTYPE)[:, None, None]).all()


# --------------------------------------------------------------------------------------------
# torus
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states", [3, 4, 7])
def test_torus_structure(n_states):
    q_range = (0.7, 1.0)
    m = torus(n_states, batch_shape=(2, 3), q_range=q_range, generator=_gen(n_states))
    S = n_states
    assert m.P.shape == (2, 3, S, 2, S)
    assert m.features.shape == (2, 3, S, S) and m.theta0.shape == (2, 3, S)
    _assert_stochastic(m.P)
    check_transition_tensor("P", m.P)  # ergodic under every full-support policy
    assert is_ergodic(m.P.mean(-2)).all()
    q = m.info["q"]
    assert q.shape == (2, 3, S)
    assert ((q >= q_range[0]) & (q <= q_range[1])).all()
    s = torch.arange(S)
    right, left = (s + 1) % S, (s - 1) % S
    side = (1 - q) / 2
    torch.testing.assert_close(m.P[..., s, 0, right], q, rtol=0, atol=1e-15)
    torch.testing.assert_close(m.P[..., s, 1, left], q, rtol=0, atol=1e-15)
    for a, other in ((0, left), (1, right)):
        torch.testing.assert_close(m.P[..., s, a, s], side, rtol=0, atol=1e-15)
        torch.testing.assert_close(m.P[..., s, a, other], side, rtol=0, atol=1e-15)
    # goal reward: 1 for arriving at state 0
    assert (m.R[..., 0] == 1).all() and (m.R[..., 1:] == 0).all()
    m2 = torus(n_states, n_features=S - 1, generator=_gen(0))
    assert m2.features.shape == (S, S - 1) and m2.theta0.shape == (S - 1,)


def test_torus_q_one():
    # odd ring with q = 1: cycles of length |S| and 2, aperiodic; even ring: periodic, refused
    m = torus(5, q_range=(1.0, 1.0), generator=_gen(1))
    check_transition_tensor("P", m.P)
    with pytest.raises(ValueError, match=r"^q_range"):
        torus(4, q_range=(1.0, 1.0), generator=_gen(1))


# --------------------------------------------------------------------------------------------
# random MDPs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_states", [2, 3, 7])
def test_random_mdp_structure(n_states):
    S = n_states
    m = random_mdp(S, batch_shape=4, generator=_gen(10 + S))
    assert isinstance(m, FiniteMDP) and m.name == "random_mdp"
    assert m.P.shape == (4, S, 2, S) and m.R.shape == (4, S, 2, S)
    assert m.features.shape == (4, S, S) and m.theta0.shape == (4, S)
    assert (m.n_states, m.n_actions, m.n_features, m.batch_shape) == (S, 2, S, torch.Size([4]))
    _assert_stochastic(m.P)
    check_transition_tensor("P", m.P)
    # every (s, a) has positive self-loop and ring-step mass (ergodic for every policy)
    s = torch.arange(S)
    assert (m.P[..., s, 0, (s + 1) % S] > 0).all() and (m.P[..., s, 1, (s - 1) % S] > 0).all()
    assert (m.P[..., s, :, s] > 0).all()
    lo, hi = reward_range(m.P, m.R)
    # normalization is an affine map of O(1) rewards: rounding-level extremes
    torch.testing.assert_close(lo, torch.zeros(4, dtype=DTYPE), rtol=0, atol=1e-13)
    torch.testing.assert_close(hi, torch.ones(4, dtype=DTYPE), rtol=0, atol=1e-13)


def test_random_mdp_unnormalized_is_standard_normal():
    m = random_mdp(6, batch_shape=200, generator=_gen(3), normalize=False)
    r = m.R.flatten()
    # 200·6·2·6 = 14400 N(0,1) draws: mean within 5/√n, std within 5·√(2/n)·... (≈ 0.03)
    assert abs(r.mean().item()) < 5 / math.sqrt(r.numel())
    assert abs(r.std().item() - 1) < 0.03
    assert "reward_max" not in m.info


def test_batch_shape_int_and_tuple():
    a = random_mdp(3, batch_shape=5, generator=_gen(0))
    b = random_mdp(3, batch_shape=(5,), generator=_gen(0))
    torch.testing.assert_close(a.P, b.P, rtol=0, atol=0)
    c = random_mdp(3, batch_shape=(), generator=_gen(0))
    assert c.P.shape == (3, 2, 3)


def test_repeat_is_copy_major():
    """Entry j·M + m of ``repeat(k)`` is MDP m (every field); a batch that is not [M] is refused."""
    mdp = random_mdp(3, batch_shape=4, generator=_gen(0))
    rep = mdp.repeat(3)
    assert rep.P.shape == (12, 3, 2, 3) and rep.theta0.shape == (12, 3)
    for j in range(3):
        for f in ("P", "R", "features", "theta0"):
            assert torch.equal(getattr(rep, f)[4 * j : 4 * (j + 1)], getattr(mdp, f))
    with pytest.raises(ValueError, match=r"^repeat"):
        random_mdp(3, generator=_gen(0)).repeat(2)


# --------------------------------------------------------------------------------------------
# γ-trap (fig 4.2)
# --------------------------------------------------------------------------------------------


def _deterministic_policies(S: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All 2^S deterministic policies: actions [K, S] (binary, state 0 most significant) and
    one-hot π [K, S, 2]."""
    acts = torch.tensor([[(k >> (S - 1 - s)) & 1 for s in range(S)] for k in range(2**S)])
    return acts, torch.nn.functional.one_hot(acts, 2).to(DTYPE)


@pytest.mark.parametrize("c", [0.3, 0.6, 0.95, 0.99])
def test_gamma_trap_threshold(c):
    """With q = 1, the discounted-optimal deterministic policy is "R everywhere" (action 0) iff
    γ² + γ > 2c/(2 − c); just below, it turns L at state 0."""
    m = gamma_trap_three_state(c, q_range=(1.0, 1.0))
    assert m.info["c"].item() == c
    # all-R earns (2 - 2c)/3 per step before normalization and is average-reward optimal
    assert m.info["Z"].item() == pytest.approx((2 - 2 * c) / 3, rel=1e-12)
    acts, pis = _deterministic_policies(3)
    g, mu = optimal_gain(m.P, m.R)
    assert (mu == 0).all() and torch.allclose(g, torch.ones(3, dtype=DTYPE), atol=1e-13)
    thr = 2 * c / (2 - c)
    g_star = (-1 + math.sqrt(1 + 4 * thr)) / 2  # root of γ² + γ = thr
    no_score = torch.zeros(3, 2, 1, dtype=DTYPE)
    for gamma in (g_star - 1e-4, g_star + 1e-4):
        if gamma >= 1:
            continue
        above = gamma**2 + gamma > thr
        out = discounted(m.P, m.R, pis, no_score, gamma)  # every deterministic policy at once
        V = out["value"]  # [8, 3]
        best = V.argmax(0)  # the optimal policy maximizes V in every state
        assert (best == best[0]).all()
        assert (V[best[0]] >= V - 1e-12).all()
        assert (acts[best[0]] == 0).all() == above
        if not above:
            assert acts[best[0]].tolist() == [1, 0, 0]
        # greedy with respect to all-R's own Q_γ (policy improvement)
        greedy = out["action_value"][0].argmax(-1)
        assert (greedy == 0).all() == above


def test_gamma_trap_normalized_max_is_one():
    m = gamma_trap_three_state(batch_shape=4, generator=_gen(7))
    c = m.info["c"]
    assert ((c >= 0.95) & (c < 1)).all()
    assert ((m.info["q"] >= 0.95) & (m.info["q"] <= 1)).all()
    _assert_stochastic(m.P)
    check_transition_tensor("P", m.P)
    _, hi = reward_range(m.P, m.R)
    torch.testing.assert_close(hi, torch.ones(4, dtype=DTYPE), rtol=0, atol=1e-12)
    # a near-deterministic sigmoid policy on the optimal actions reaches it (logits ±40)
    _, mu = optimal_gain(m.P, m.R)
    logits = 40.0 * (1.0 - 2.0 * mu.to(DTYPE))
    theta = torch.linalg.solve(m.features, logits.unsqueeze(-1)).squeeze(-1)
    Rv = average_reward(m.P, m.R, sigmoid_pi(m.features, theta))
    assert ((Rv - 1).abs() < 1e-6).all()
    # the edge rewards are antisymmetric: r(s → s') = -r(s' → s), self-loops pay nothing
    edge = m.R[..., :, 0, :]
    torch.testing.assert_close(edge, -edge.transpose(-1, -2), rtol=0, atol=0)
    # tensor c with the batch shape
    cs = torch.tensor([0.5, 0.7], dtype=DTYPE)
    m2 = gamma_trap_three_state(cs, batch_shape=2, generator=_gen(8))
    torch.testing.assert_close(m2.info["c"], cs, rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# seeding, make_mdp, argument checks
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "build",
    [
        lambda g: torus(5, batch_shape=2, generator=g),
        lambda g: random_mdp(4, batch_shape=2, generator=g),
        lambda g: gamma_trap_three_state(batch_shape=2, generator=g),
    ],
    ids=["torus", "random_mdp", "gamma_trap"],
)
def test_seeding_reproducible(build):
    a, b, c = build(_gen(42)), build(_gen(42)), build(_gen(43))
    for key in ("P", "R", "features", "theta0"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key
    assert not torch.equal(a.features, c.features)


def test_make_mdp():
    a = make_mdp("random_mdp", n_states=4, generator=_gen(1))
    b = random_mdp(4, generator=_gen(1))
    assert torch.equal(a.R, b.R)
    assert make_mdp("kakade_two_state").name == "kakade_two_state"
    with pytest.raises(ValueError, match=r"^name"):
        make_mdp("gridworld")


@pytest.mark.parametrize(
    "call,field",
    [
        (lambda: random_mdp(1), "n_states"),
        (lambda: random_mdp(2.5), "n_states"),
        (lambda: random_mdp("3"), "n_states"),
        (lambda: torus(2), "n_states"),
        (lambda: torus(5, n_features=0), "n_features"),
        (lambda: torus(5, q_range=(0.9, 0.8)), r"q_range\[1\]"),
        (lambda: torus(5, q_range=(-0.1, 1.0)), r"q_range\[0\]"),
        (lambda: torus(5, q_range=(0.5, 1.2)), r"q_range\[1\]"),
        (lambda: torus(5, q_range=0.9), "q_range"),
        (lambda: torus(5, theta_std=-1.0), "theta_std"),
        (lambda: torus(5, batch_shape=(0,)), "batch_shape"),
        (lambda: gamma_trap_three_state(0.0), "c"),
        (lambda: gamma_trap_three_state(1.0), "c"),
        (lambda: gamma_trap_three_state(1.5), "c"),
        (lambda: gamma_trap_three_state(-0.1), "c"),
        (lambda: gamma_trap_three_state(float("nan")), "c"),
        (lambda: gamma_trap_three_state(torch.tensor([0.5, 0.6, 0.7]), batch_shape=2), "c"),
        (lambda: gamma_trap_three_state(0.5, q_range=(0.99, 0.95)), r"q_range\[1\]"),
    ],
)
def test_bad_arguments_raise(call, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        call()
