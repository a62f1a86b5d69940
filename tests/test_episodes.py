"""Episode ends, terminal states and feature maps in the streaming losses and critics.

The pendulum has 20 s episodes: a ``("next", "done")`` entry must reset the traces of the chains
whose episode ended (and only theirs), ``("next", "terminated")`` must drop the bootstrap, and
the critics must accept a feature map (the normalized RBF network) in place of features. Each
test compares against the same recursion driven by hand, so the tolerances are rounding only.
"""

from __future__ import annotations

import pytest
import torch
from stream_helpers import small_slice

from torchrl_nsg.modules import ScorePolicy, SigmoidPolicy, TDLambdaValueCritic
from torchrl_nsg.objectives import ExtendedNTDLoss, KimuraACLoss, NACLoss, NTDLoss

GAMMA = 0.9


def _with_done(td, chain: tuple[int, int], t: int):
    """A copy of ``td`` whose ``("next", "done")`` is set for one chain after step ``t``."""
    td = td.clone()
    done = torch.zeros(td.batch_size, dtype=torch.bool)
    done[(*chain, t)] = True
    td.set(("next", "done"), done.unsqueeze(-1))
    return td


def _critic(policy: SigmoidPolicy, feature_map=None, n: int | None = None):
    return TDLambdaValueCritic(
        n or policy.n_features,
        alpha_v=0.05,
        gamma=GAMMA,
        lam=0.7,
        population_shape=policy.population_shape,
        feature_map=feature_map,
    )


def test_finite_policies_are_score_policies():
    policy = SigmoidPolicy(4, population_shape=(3,))
    assert isinstance(policy, ScorePolicy)
    assert policy.n_params == 4


@pytest.mark.parametrize("make", ["ntd", "extended", "kimura"])
def test_done_resets_only_that_chain(make):
    """A done after step t of chain (1, 2) = running to t, zeroing that chain's traces by
    hand, and running on; the other chains are untouched (their traces carry over)."""
    policy, _, td = small_slice(steps=12)
    t_done, chain = 5, (1, 2)

    def build():
        critic = _critic(policy)
        if make == "ntd":
            return NTDLoss(policy, critic, gamma=GAMMA, lam_w=0.8, alpha_w=0.1)
        if make == "extended":
            return ExtendedNTDLoss(
                policy, critic, gamma=GAMMA, lam_w=0.8, alpha_w=0.1, alpha_b=0.05, lam_b=0.5
            )
        return KimuraACLoss(policy, critic, gamma=GAMMA, lam=0.8)

    traces = {"ntd": ["z_w"], "extended": ["z_w", "z_b"], "kimura": ["z"]}[make]
    auto = build()
    auto(_with_done(td, chain, t_done))
    manual = build()
    manual(td[..., : t_done + 1])
    for name in traces:
        getattr(manual, name)[chain].zero_()
    manual.value_critic.z[chain].zero_()
    manual(td[..., t_done + 1 :])
    for name in (*traces, "steps"):
        torch.testing.assert_close(getattr(auto, name), getattr(manual, name), rtol=0, atol=1e-13)
    torch.testing.assert_close(auto.value_critic.v, manual.value_critic.v, rtol=0, atol=1e-13)
    # and the reset mattered: without the done entry the states differ
    plain = build()
    plain(td)
    assert (getattr(plain, traces[0]) - getattr(auto, traces[0])).abs().max() > 1e-3


def test_done_in_slices_of_one_equals_whole_slice():
    policy, _, td = small_slice(steps=10)
    td = _with_done(td, (0, 0), 3)
    whole = NTDLoss(policy, _critic(policy), gamma=GAMMA, lam_w=0.5)
    whole(td)
    steps = NTDLoss(policy, _critic(policy), gamma=GAMMA, lam_w=0.5)
    for t in range(td.batch_size[-1]):
        steps(td[..., t : t + 1])
    torch.testing.assert_close(whole.w, steps.w, rtol=0, atol=1e-14)
    torch.testing.assert_close(whole.z_w, steps.z_w, rtol=0, atol=1e-14)


def test_terminated_drops_the_bootstrap():
    """δ_v at a terminal s_{t+1} is r − V̂(s_t)."""
    policy, _, td = small_slice(steps=3)
    critic = _critic(policy)
    critic.v.copy_(torch.randn(critic.v.shape, dtype=critic.v.dtype))
    term = torch.zeros(td.batch_size, dtype=torch.bool)
    term[..., 0] = True
    td = td.clone()
    td.set(("next", "terminated"), term.unsqueeze(-1))
    v0 = critic.v.clone()
    loss = NTDLoss(policy, critic, gamma=GAMMA)
    out = loss(td[..., :1])
    r = td["next", "reward"][..., 0, 0]
    expected = (r - (td["observation"][..., 0, :] * v0.unsqueeze(1)).sum(-1)).mean(-1)
    torch.testing.assert_close(out["td_error"], expected, rtol=0, atol=1e-14)


def test_critic_feature_map_equals_mapped_features():
    """A critic with a feature map on raw inputs = the same critic on pre-mapped features."""
    policy, _, td = small_slice(steps=8)
    W = torch.randn(
        policy.n_features, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3)
    )

    def fmap(x):
        return torch.tanh(x @ W)

    mapped = td.clone()
    mapped.set("observation", fmap(td["observation"]))
    mapped.set(("next", "observation"), fmap(td["next", "observation"]))
    a = _critic(policy, fmap, 6)
    b = _critic(policy, None, 6)
    da, db = a.update(td), b.update(mapped)
    torch.testing.assert_close(da, db, rtol=0, atol=0)
    torch.testing.assert_close(a.v, b.v, rtol=0, atol=0)
    torch.testing.assert_close(a.value(td["observation"]), b.value(mapped["observation"]))


def test_nac_feature_map_equals_mapped_observation():
    """NAC's value features through ``feature_map`` = NAC on a policy whose observation is
    already mapped (here the identity on one-hot features, with a scale to make it count)."""
    policy, _, td = small_slice(steps=8)

    def fmap(x):
        return 2.0 * x

    a = NACLoss(policy, feature_map=fmap, gamma=GAMMA)
    b = NACLoss(policy, gamma=GAMMA)
    oa = a(td)
    b(td)
    # φ → 2φ scales the value rows and columns of A (and the value entries of b) by 2
    d = policy.n_features
    torch.testing.assert_close(a.A[..., :d, :d], b.A[..., :d, :d], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(a.A[..., d:, d:], 4.0 * b.A[..., d:, d:], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(a.b[..., d:], 2.0 * b.b[..., d:], rtol=1e-13, atol=1e-13)
    assert oa["value_weights"].shape == (*policy.population_shape, d)


def test_analytic_b2_matches_gaussian_moments():
    """Extended NTD*'s b₂(s, ŵ) = E{‖ψ‖² ŵᵀψ | s} / E{‖ψ‖² | s} for the Gaussian MLP policy:
    the closed form against 400 000 sampled actions per state (4 states). The Monte Carlo ratio
    has a relative standard error ≈ 0.5 % here; tolerance 3 %."""
    from torchrl_nsg.modules import GaussianMLPPolicy, NormalizedRBF

    gen = torch.Generator().manual_seed(0)
    policy = GaussianMLPPolicy(3, 10, generator=gen, sigma_min=0.3)
    rbf = NormalizedRBF((3, 3))
    critic = TDLambdaValueCritic(
        rbf.n_features, alpha_v=0.05, gamma=0.98, feature_map=rbf.from_observation
    )
    loss = ExtendedNTDLoss(policy, critic, gamma=0.98, b2="analytic")
    x = torch.tensor([0.3, 2.0, -1.0, 3.1], dtype=torch.float64)
    v = torch.tensor([0.5, -2.0, 4.0, 0.0], dtype=torch.float64)
    obs = torch.stack([v, x.sin(), x.cos()], -1)  # [4, 3]
    w = torch.randn(policy.n_params, dtype=torch.float64, generator=gen)
    exact = loss.analytic_b2(obs, w)  # [4]
    M = 400_000
    with torch.no_grad():
        mu, sigma = policy.mean_std(obs)  # [4], [4]
        u = mu + sigma * torch.randn(M, 4, dtype=torch.float64, generator=gen)
        psi = policy.score(obs.expand(M, 4, 3), u.unsqueeze(-1))  # [M, 4, d]
        exact = exact.detach()
    sq = (psi * psi).sum(-1)
    mc = (sq * (psi @ w)).mean(0) / sq.mean(0)
    torch.testing.assert_close(exact, mc, rtol=0.03, atol=0.03 * exact.abs().max().item())
    assert exact.abs().min() > 1e-3  # the comparison is not between zeros
