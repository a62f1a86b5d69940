"""Finite-action policies (``torchrl_nsg.modules.finite_policies``): analytic scores, tables with
population dims, the TorchRL actor interface, sampling and argument checks."""

from __future__ import annotations

import math

import pytest
import torch
from exact_helpers import DTYPE
from tensordict import TensorDict
from tensordict.nn import set_interaction_type

from torchrl_nsg.modules.finite_policies import SigmoidPolicy, SoftmaxPolicy

# analytic scores and autograd evaluate the same O(1) expressions in a different order:
# agreement to a few ulps
SCORE_TOL = 1e-14


def _randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=DTYPE)


def _autograd_scores(policy, features: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """∇θ ln π(a|s) by autograd for a single θ [n]: table [S, A] -> [S, A, n]."""

    def log_table(th):  # θ [n] -> [1, ..., 1, n] against features [S, *feature_shape]
        return policy.log_probs(features, th.reshape(*([1] * (features.ndim - 1)), -1))

    return torch.autograd.functional.jacobian(log_table, theta)


def _sigmoid(n=3, **kw):
    return SigmoidPolicy(n, **kw)


def _softmax(n=3, A=4, **kw):
    return SoftmaxPolicy(A, n, **kw)


# --------------------------------------------------------------------------------------------
# scores and tables
# --------------------------------------------------------------------------------------------


def test_sigmoid_scores_match_autograd():
    n, S = 3, 6
    theta = _randn(n, seed=1)
    pol = SigmoidPolicy(n, theta0=theta)
    feats = 2.0 * _randn(S, n, seed=2)
    pi, score = pol.table(feats)
    assert pi.shape == (S, 2) and score.shape == (S, 2, n)
    torch.testing.assert_close(pi.sum(-1), torch.ones(S, dtype=DTYPE), rtol=0, atol=1e-15)
    u = feats @ theta
    torch.testing.assert_close(pi[:, 0], torch.sigmoid(u), rtol=1e-15, atol=0)
    J = _autograd_scores(pol, feats, theta.clone())
    torch.testing.assert_close(score, J, rtol=0, atol=SCORE_TOL)
    # Σ_a π ψ = 0
    assert (pi.unsqueeze(-1) * score).sum(-2).abs().max() < SCORE_TOL
    # actor-style score of given actions
    act = torch.tensor([0, 1, 1, 0, 1, 0])
    torch.testing.assert_close(
        pol.score(feats, act), J[torch.arange(S), act], rtol=0, atol=SCORE_TOL
    )


def test_softmax_scores_match_autograd():
    n, S, A = 3, 5, 4
    theta = _randn(n, seed=3)
    pol = SoftmaxPolicy(A, n, theta0=theta)
    feats = _randn(S, A, n, seed=4)
    pi, score = pol.table(feats)
    assert pi.shape == (S, A) and score.shape == (S, A, n)
    torch.testing.assert_close(pi, torch.softmax(feats @ theta, -1), rtol=1e-14, atol=0)
    J = _autograd_scores(pol, feats, theta.clone())
    torch.testing.assert_close(score, J, rtol=0, atol=SCORE_TOL)
    assert (pi.unsqueeze(-1) * score).sum(-2).abs().max() < SCORE_TOL
    act = torch.tensor([3, 0, 2, 1, 1])
    torch.testing.assert_close(
        pol.score(feats, act), J[torch.arange(S), act], rtol=0, atol=SCORE_TOL
    )


def test_sigmoid_saturated_probabilities_are_finite():
    pol = SigmoidPolicy(1, theta0=torch.tensor([1.0], dtype=DTYPE))
    feats = torch.tensor([[-800.0], [0.0], [800.0]], dtype=DTYPE)
    pi, score = pol.table(feats)
    assert torch.isfinite(pi).all() and torch.isfinite(score).all()
    lp = pol.log_probs(feats)
    assert torch.isfinite(lp).all()
    assert lp[0, 0].item() == pytest.approx(-800.0) and lp[2, 1].item() == pytest.approx(-800.0)
    # near saturation ψ(s, a₀) = π(a₁|s)·φ keeps its relative accuracy (1 - σ(40) would round
    # to 0): the exact layer's logit-coordinate solves need it
    feats = torch.tensor([[40.0], [-40.0]], dtype=DTYPE)
    _, score = pol.table(feats)
    p1 = torch.tensor([math.exp(-40.0) / (1 + math.exp(-40.0))], dtype=DTYPE)
    torch.testing.assert_close(score[0, 0], p1 * 40.0, rtol=1e-14, atol=0)
    torch.testing.assert_close(score[1, 1], p1 * 40.0, rtol=1e-14, atol=0)


@pytest.mark.parametrize("make,fshape", [(_sigmoid, (3,)), (_softmax, (4, 3))])
def test_table_shapes_with_population(make, fshape):
    N, S = 5, 7
    A = 2 if len(fshape) == 1 else fshape[0]
    thetas = _randn(N, 3, seed=5)
    pol = make(population_shape=(N,), theta0=thetas)
    for feats in (_randn(S, *fshape, seed=6), _randn(N, S, *fshape, seed=7)):
        pi, score = pol.table(feats)
        assert pi.shape == (N, S, A) and score.shape == (N, S, A, 3)
        for i in range(N):  # learner i uses its own θ_i
            single = make(theta0=thetas[i])
            f_i = feats if feats.ndim == 1 + len(fshape) else feats[i]
            pi_i, sc_i = single.table(f_i)
            # batched and single evaluations may round differently: 1 ulp of O(1) values
            torch.testing.assert_close(pi[i], pi_i, rtol=0, atol=1e-15)
            torch.testing.assert_close(score[i], sc_i, rtol=0, atol=1e-15)
    # two population dims
    pol2 = make(population_shape=(2, 3), theta0=_randn(2, 3, 3, seed=8))
    pi, score = pol2.table(_randn(S, *fshape, seed=9))
    assert pi.shape == (2, 3, S, A) and score.shape == (2, 3, S, A, 3)
    # a single shared θ broadcast to the population
    pol3 = make(population_shape=(N,), theta0=thetas[0])
    assert torch.equal(pol3.theta.detach(), thetas[0].expand(N, 3))


def test_table_is_differentiable_in_theta():
    pol = SigmoidPolicy(3, population_shape=(2,), theta0=_randn(2, 3, seed=10))
    feats = _randn(4, 3, seed=11)
    pi, _ = pol.table(feats)
    pi[..., 0].sum().backward()
    # ∂σ(θᵀφ)/∂θ = π₀π₁φ
    ref = (pi[..., 0] * pi[..., 1]).detach().unsqueeze(-1) * feats
    torch.testing.assert_close(pol.theta.grad, ref.sum(-2), rtol=1e-14, atol=1e-15)


# --------------------------------------------------------------------------------------------
# actor interface
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make,fshape", [(_sigmoid, (3,)), (_softmax, (4, 3))])
@pytest.mark.parametrize("batch", [(6,), (6, 5)])
def test_actor_forward_with_population(make, fshape, batch):
    N = batch[0]
    A = 2 if len(fshape) == 1 else fshape[0]
    pol = make(population_shape=(N,), theta0=_randn(N, 3, seed=12))
    assert pol.in_keys == ["observation"] and pol.out_keys == ["action", "action_log_prob"]
    obs = _randn(*batch, *fshape, seed=13)
    td = TensorDict({"observation": obs}, batch_size=batch)
    out = pol(td)
    assert out is td
    action, lp = td["action"], td["action_log_prob"]
    assert action.shape == batch and action.dtype == torch.long
    assert ((action >= 0) & (action < A)).all()
    assert lp.shape == batch and lp.dtype == DTYPE
    torch.testing.assert_close(lp, pol.log_prob(obs, action), rtol=0, atol=0)
    # the leading batch index picks the learner
    for i in range(N):
        single = make(theta0=pol.theta.detach()[i])
        torch.testing.assert_close(lp[i], single.log_prob(obs[i], action[i]), rtol=0, atol=1e-15)
    probs = pol.probs(obs)
    assert probs.shape == (*batch, A)
    torch.testing.assert_close(lp, probs.gather(-1, action.unsqueeze(-1)).squeeze(-1).log())


def test_actor_without_population_takes_any_batch():
    pol = SigmoidPolicy(2, theta0=torch.tensor([0.5, -1.0], dtype=DTYPE))
    for batch in ((), (4,), (3, 5)):
        td = TensorDict({"observation": _randn(*batch, 2, seed=14)}, batch_size=batch)
        pol(td)
        assert td["action"].shape == batch and td["action_log_prob"].shape == batch
    # float32 observations (as an environment may emit) are accepted
    td = TensorDict({"observation": torch.ones(3, 2)}, batch_size=[3])
    pol(td)
    assert torch.isfinite(td["action_log_prob"]).all()


def test_custom_keys():
    pol = SigmoidPolicy(
        2, observation_key="phi", action_key="a", log_prob_key="logp", theta0=[1.0, 2.0]
    )
    td = TensorDict({"phi": _randn(4, 2, seed=15)}, batch_size=[4])
    pol(td)
    assert set(td.keys()) == {"phi", "a", "logp"}
    assert pol.in_keys == ["phi"] and pol.out_keys == ["a", "logp"]
    assert "theta" in dict(pol.named_parameters())


def _binomial_ok(count: torch.Tensor, n: int, p: torch.Tensor) -> bool:
    """|count/n - p| within 5 binomial standard deviations (two-sided p ≈ 6e-7 per entry)."""
    sd = (p * (1 - p) / n).sqrt()
    return bool(((count / n - p).abs() <= 5 * sd + 1e-12).all())


def test_sampling_frequencies_match_probs():
    n_draws = 40000
    # sigmoid, a population of 3 learners with different θ, one fixed state each
    thetas = torch.tensor([[0.3], [-1.2], [2.0]], dtype=DTYPE)
    pol = SigmoidPolicy(1, population_shape=(3,), theta0=thetas)
    obs = torch.ones(3, n_draws, 1, dtype=DTYPE)
    td = TensorDict({"observation": obs}, batch_size=[3, n_draws])
    pol(td)
    p0 = torch.sigmoid(thetas.squeeze(-1))
    assert _binomial_ok((td["action"] == 0).sum(-1).to(DTYPE), n_draws, p0)
    # softmax with 4 actions
    sm = SoftmaxPolicy(4, 2, theta0=torch.tensor([1.0, -0.5], dtype=DTYPE))
    feats = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, -1.0]], dtype=DTYPE)
    td = TensorDict({"observation": feats.expand(n_draws, 4, 2)}, batch_size=[n_draws])
    sm(td)
    p = torch.softmax(feats @ sm.theta.detach(), -1)
    counts = torch.bincount(td["action"], minlength=4).to(DTYPE)
    assert _binomial_ok(counts, n_draws, p)


@pytest.mark.parametrize("itype", ["deterministic", "mode", "median", "mean"])
def test_deterministic_interaction_gives_argmax(itype):
    N = 4
    sm = SoftmaxPolicy(3, 2, population_shape=(N,), theta0=_randn(N, 2, seed=16))
    obs = _randn(N, 50, 3, 2, seed=17)
    td = TensorDict({"observation": obs}, batch_size=[N, 50])
    with set_interaction_type(itype):
        sm(td)
    assert torch.equal(td["action"], sm.probs(obs).argmax(-1))
    torch.testing.assert_close(
        td["action_log_prob"], sm.log_prob(obs, td["action"]), rtol=0, atol=0
    )
    # random interaction samples: with these probabilities, not every draw is the argmax
    with set_interaction_type("random"):
        sm(td)
    assert not torch.equal(td["action"], sm.probs(obs).argmax(-1))


def test_sigmoid_deterministic_action_follows_logit_sign():
    pol = SigmoidPolicy(1, theta0=torch.tensor([1.0], dtype=DTYPE))
    obs = torch.tensor([[-2.0], [-0.1], [0.1], [3.0]], dtype=DTYPE)
    td = TensorDict({"observation": obs}, batch_size=[4])
    with set_interaction_type("deterministic"):
        pol(td)
    assert td["action"].tolist() == [1, 1, 0, 0]  # action 0 iff θᵀφ > 0
    lp = td["action_log_prob"]
    assert lp[3].item() == pytest.approx(-math.log1p(math.exp(-3.0)), rel=1e-14)


# --------------------------------------------------------------------------------------------
# bad inputs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"theta0": torch.zeros(4, dtype=DTYPE)}, "theta0"),
        ({"theta0": torch.tensor(1.0)}, "theta0"),
        ({"theta0": torch.tensor([1.0, float("nan"), 0.0])}, "theta0"),
        ({"theta0": torch.tensor([1.0, float("inf"), 0.0])}, "theta0"),
        ({"theta0": "abc"}, "theta0"),
        ({"population_shape": (3,), "theta0": torch.zeros(4, 3)}, "theta0"),
        ({"population_shape": (3,), "theta0": torch.zeros(2, 3, 3)}, "theta0"),
        ({"population_shape": (0,)}, "population_shape"),
    ],
)
def test_bad_constructor_arguments(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        SigmoidPolicy(3, **kwargs)


def test_bad_sizes():
    with pytest.raises(ValueError, match=r"^n_features"):
        SigmoidPolicy(0)
    with pytest.raises(ValueError, match=r"^n_actions"):
        SoftmaxPolicy(1, 3)


def test_bad_feature_shapes():
    pol = SigmoidPolicy(3, population_shape=(4,))
    with pytest.raises(ValueError, match=r"^observation"):
        pol(TensorDict({"observation": torch.zeros(4, 2, dtype=DTYPE)}, batch_size=[4]))
    with pytest.raises(ValueError, match=r"^features"):  # table without an S dim
        pol.table(torch.zeros(3, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^features"):  # table batch vs population
        pol.table(torch.zeros(5, 6, 3, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"^observation"):
        pol.table(torch.zeros(6, 2, dtype=DTYPE))
    sm = SoftmaxPolicy(3, 2)
    with pytest.raises(ValueError, match=r"^observation"):  # per-action features needed
        sm.probs(torch.zeros(5, 2, dtype=DTYPE))


@pytest.mark.parametrize("batch", [(5,), (2, 4), (7, 4)])
def test_batch_must_start_with_population(batch):
    pol = SigmoidPolicy(3, population_shape=(4,))
    td = TensorDict({"observation": torch.zeros(*batch, 3, dtype=DTYPE)}, batch_size=batch)
    with pytest.raises(ValueError, match="population shape"):
        pol(td)
