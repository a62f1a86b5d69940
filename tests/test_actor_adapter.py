"""The score adapter for TorchRL actors (``torchrl_nsg.modules.actor_adapter``): equivalence with
the analytic finite policies, per-sample scores against per-sample autograd for deep discrete and
continuous actors, the direction-to-parameters map, populations, and argument checks."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical, Normal
from torchrl.modules import (
    MLP,
    IndependentNormal,
    NormalParamExtractor,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
)
from torchrl.modules.distributions import Delta

from torchrl_nsg.modules import ActorScorePolicy, SigmoidPolicy, SoftmaxPolicy

DTYPE = torch.float64
# equivalence with the analytic policies: the same O(1) expressions in another order, a few
# ulps apart; 1e-10 is the acceptance bound of issue 11
EQUIV_TOL = 1e-10
# ψ of a 2x64 MLP against per-sample autograd: the same float64 graph, batched vs unbatched
# matmuls (sums of 64 O(1) terms): agreement to ~1e-14, bound 1e-12
AUTOGRAD_TOL = 1e-12


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _randn(*shape, seed=0):
    return torch.randn(*shape, generator=_gen(seed), dtype=DTYPE)


class _AppendZero(nn.Module):
    """u [..., 1] -> logits [..., 2] = [u, 0]: softmax gives π(a₀) = σ(u)."""

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return torch.cat([u, torch.zeros_like(u)], -1)


class _SqueezeLast(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.squeeze(-1)


def _sigmoid_actor(theta: torch.Tensor) -> ProbabilisticActor:
    lin = nn.Linear(theta.shape[-1], 1, bias=False).to(DTYPE)
    with torch.no_grad():
        lin.weight.copy_(theta.reshape(1, -1))
    mod = TensorDictModule(nn.Sequential(lin, _AppendZero()), ["observation"], ["logits"])
    return ProbabilisticActor(mod, in_keys=["logits"], distribution_class=Categorical)


def _softmax_actor(theta: torch.Tensor) -> ProbabilisticActor:
    lin = nn.Linear(theta.shape[-1], 1, bias=False).to(DTYPE)
    with torch.no_grad():
        lin.weight.copy_(theta.reshape(1, -1))
    mod = TensorDictModule(nn.Sequential(lin, _SqueezeLast()), ["observation"], ["logits"])
    return ProbabilisticActor(mod, in_keys=["logits"], distribution_class=Categorical)


def _mlp_actor(
    dist=Categorical, n_obs=4, n_act=2, seed=0, return_log_prob=False
) -> ProbabilisticActor:
    """The 2x64 tanh MLP actor (CartPole-sized observations for the defaults)."""
    torch.manual_seed(seed)
    continuous = dist in (Normal, IndependentNormal, TanhNormal)
    out = 2 * n_act if continuous else n_act
    layers = [
        MLP(in_features=n_obs, out_features=out, num_cells=[64, 64], activation_class=nn.Tanh)
    ]
    keys = ["logits"]
    if continuous:
        layers.append(NormalParamExtractor())
        keys = ["loc", "scale"]
    mod = TensorDictModule(nn.Sequential(*layers).to(DTYPE), ["observation"], keys)
    return ProbabilisticActor(
        mod, in_keys=keys, distribution_class=dist, return_log_prob=return_log_prob
    )


def _autograd_scores(actor, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """ψ [B, d] by a plain per-sample autograd loop (named_parameters order)."""
    params = [p for p in actor.parameters() if p.requires_grad]
    rows = []
    for o, a in zip(obs, act, strict=True):
        lp = actor.get_dist(TensorDict({"observation": o}, [])).log_prob(a).sum()
        rows.append(torch.cat([g.reshape(-1) for g in torch.autograd.grad(lp, params)]))
    return torch.stack(rows)


def _random_actions(dist, B, n_act, seed):
    g = _gen(seed)
    if dist is Categorical:
        return torch.randint(0, n_act, (B,), generator=g)
    if dist is OneHotCategorical:
        return nn.functional.one_hot(torch.randint(0, n_act, (B,), generator=g), n_act)
    if dist is TanhNormal:
        return 1.8 * torch.rand(B, n_act, generator=g, dtype=DTYPE) - 0.9
    return torch.randn(B, n_act, generator=g, dtype=DTYPE)


# --------------------------------------------------------------------------------------------
# equivalence with the analytic finite policies (issue 11 item 3)
# --------------------------------------------------------------------------------------------


# (population, chains per learner): the vmap(grad) path, and one sample (per learner), the
# plain-autograd path of the per-step runner
@pytest.mark.parametrize("pop,rest", [((), (50,)), ((4,), (50,)), ((), ()), ((4,), ())])
def test_bernoulli_actor_equals_sigmoid_policy(pop, rest):
    n = 3
    theta = _randn(*pop, n, seed=1)
    ref = SigmoidPolicy(n, population_shape=pop, theta0=theta)
    if pop:
        # learner i's weight = θ_i: a population built by copy, then overwritten per learner
        adapter = ActorScorePolicy(_sigmoid_actor(theta[0]), pop)
        with torch.no_grad():
            adapter.actor.get_parameter(adapter.parameter_names[0]).copy_(theta.unsqueeze(-2))
    else:
        adapter = ActorScorePolicy(_sigmoid_actor(theta))
    assert adapter.n_params == n and adapter.feature_shape == (n,)
    torch.testing.assert_close(adapter.theta, theta, rtol=0, atol=0)
    obs = 2.0 * _randn(*pop, *rest, n, seed=2)
    act = torch.randint(0, 2, (*pop, *rest), generator=_gen(3))
    torch.testing.assert_close(adapter.score(obs, act), ref.score(obs, act), rtol=0, atol=EQUIV_TOL)
    torch.testing.assert_close(
        adapter.log_prob(obs, act), ref.log_prob(obs, act), rtol=0, atol=EQUIV_TOL
    )
    # the same uniforms through the same CDF comparison: the same actions and scores
    a1, psi1 = adapter.sample_with_score(obs, _gen(4))
    a2, psi2 = ref.sample_with_score(obs, _gen(4))
    assert torch.equal(a1, a2) and (a1.numel() < 50 or 0 < a1.sum() < a1.numel())
    torch.testing.assert_close(psi1, psi2, rtol=0, atol=EQUIV_TOL)
    assert torch.equal(adapter.sample(obs, _gen(4)), a1)


def test_per_action_feature_actor_equals_softmax_policy():
    n, A, R = 3, 4, 40
    theta = _randn(n, seed=5)
    ref = SoftmaxPolicy(A, n, theta0=theta)
    adapter = ActorScorePolicy(_softmax_actor(theta), feature_shape=(A, n))
    obs = _randn(R, A, n, seed=6)
    act = torch.randint(0, A, (R,), generator=_gen(7))
    torch.testing.assert_close(adapter.score(obs, act), ref.score(obs, act), rtol=0, atol=EQUIV_TOL)
    torch.testing.assert_close(
        adapter.log_prob(obs, act), ref.log_prob(obs, act), rtol=0, atol=EQUIV_TOL
    )


# --------------------------------------------------------------------------------------------
# deep actors
# --------------------------------------------------------------------------------------------


def test_mlp_actor_scores_and_direction_map():
    actor = _mlp_actor()
    policy = ActorScorePolicy(actor)
    d = sum(p.numel() for p in actor.parameters())
    assert policy.n_params == d == 4 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2
    assert policy.feature_shape == (4,) and policy.action_shape == ()
    assert list(policy.parameters()) == list(actor.parameters())  # the user's own parameters
    obs = _randn(32, 4, seed=1)
    act = torch.randint(0, 2, (32,), generator=_gen(2))
    psi = policy.score(obs, act)
    assert psi.shape == (32, d) and torch.isfinite(psi).all() and not psi.requires_grad
    torch.testing.assert_close(psi, _autograd_scores(actor, obs, act), rtol=0, atol=AUTOGRAD_TOL)
    # one sample (the plain-autograd path), with and without a batch dim
    torch.testing.assert_close(policy.score(obs[:1], act[:1]), psi[:1], rtol=0, atol=AUTOGRAD_TOL)
    torch.testing.assert_close(policy.score(obs[3], act[3]), psi[3], rtol=0, atol=AUTOGRAD_TOL)
    # under the per-step runner's torch.no_grad: the same scores
    with torch.no_grad():
        torch.testing.assert_close(policy.score(obs, act), psi, rtol=0, atol=0)
        torch.testing.assert_close(policy.score(obs[:1], act[:1]), psi[:1], rtol=0, atol=1e-12)
    # any batch shape
    torch.testing.assert_close(
        policy.score(obs.reshape(4, 8, 4), act.reshape(4, 8)), psi.reshape(4, 8, d)
    )
    # θ is a read-only snapshot in named_parameters order
    flat = torch.cat([p.detach().reshape(-1) for p in actor.parameters()])
    assert torch.equal(policy.theta, flat)
    with pytest.raises(RuntimeError):
        policy.theta.add_(1.0)
    # loss_actor: grad = −direction on each parameter
    direction = _randn(d, seed=3)
    parts = policy.unflatten(direction)
    assert list(parts) == [n for n, _ in actor.named_parameters()]
    policy.loss_actor(direction).backward()
    for (name, p), w in zip(actor.named_parameters(), parts.values(), strict=True):
        assert p.grad.shape == p.shape
        torch.testing.assert_close(p.grad, -w, rtol=0, atol=1e-12, msg=name)
    # apply_direction_: each parameter moves by lr·direction
    before = [p.detach().clone() for p in actor.parameters()]
    policy.apply_direction_(direction, 0.01)
    for p, b, w in zip(actor.parameters(), before, parts.values(), strict=True):
        torch.testing.assert_close(p.detach() - b, 0.01 * w, rtol=0, atol=1e-15)
    # and an optimizer over policy.parameters() does the same
    opt = torch.optim.SGD(policy.parameters(), lr=0.01)
    opt.zero_grad()
    policy.loss_actor(direction).backward()
    mid = [p.detach().clone() for p in actor.parameters()]
    opt.step()
    for p, b, w in zip(actor.parameters(), mid, parts.values(), strict=True):
        torch.testing.assert_close(p.detach() - b, 0.01 * w, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dist", [Normal, IndependentNormal, TanhNormal, OneHotCategorical])
def test_deep_actor_scores_match_per_sample_autograd(dist):
    n_act = 2 if dist is not OneHotCategorical else 3
    actor = _mlp_actor(dist, n_obs=3, n_act=n_act, seed=1)
    policy = ActorScorePolicy(actor)
    obs = _randn(16, 3, seed=2)
    act = _random_actions(dist, 16, n_act, seed=3)
    assert policy.action_shape == (n_act,)
    psi = policy.score(obs, act)
    torch.testing.assert_close(psi, _autograd_scores(actor, obs, act), rtol=0, atol=AUTOGRAD_TOL)
    lp = policy.log_prob(obs, act)
    ref = torch.stack(
        [
            actor.get_dist(TensorDict({"observation": o}, [])).log_prob(a).sum()
            for o, a in zip(obs, act, strict=True)
        ]
    )
    torch.testing.assert_close(lp, ref, rtol=0, atol=AUTOGRAD_TOL)
    # one forward for action and score: ψ equals the score of the drawn action. TanhNormal: the
    # pre-image differs from atanh(action) by rounding amplified by 1/(1 − a²) (≤ e^{2|x|}/4
    # ≈ 1e4 for |x| < 5): agreement to ~1e-12 relative, bound 1e-8
    a, psi_a = policy.sample_with_score(obs, _gen(4))
    assert a.shape == act.shape and torch.isfinite(psi_a).all()
    torch.testing.assert_close(psi_a, policy.score(obs, a), rtol=0, atol=1e-8)
    # the batched forward of sample() and the per-sample one: the same noise, actions a few
    # ulps apart (continuous) or equal (discrete)
    torch.testing.assert_close(policy.sample(obs, _gen(4)), a, rtol=0, atol=1e-13)


def test_tanh_normal_saturated_draw_keeps_a_finite_score():
    """A draw deep in tanh's saturation (x ≈ 30, the action 1 − O(1e-16)): ψ is taken at the
    pre-image x, finite and equal to ∂ ln N(x; µθ, σθ)/∂θ; from the rounded action, atanh could
    not recover x."""
    lin = nn.Linear(1, 2, bias=False).to(DTYPE)  # loc = w₀·s, scale = softplus-ish(w₁·s)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[30.0], [0.0]], dtype=DTYPE))
    mod = TensorDictModule(
        nn.Sequential(lin, NormalParamExtractor()), ["observation"], ["loc", "scale"]
    )
    actor = ProbabilisticActor(mod, in_keys=["loc", "scale"], distribution_class=TanhNormal)
    policy = ActorScorePolicy(actor)
    obs = torch.ones(8, 1, dtype=DTYPE)
    a, psi = policy.sample_with_score(obs, _gen(0))
    assert (a > 1 - 1e-6).all() and torch.isfinite(psi).all()
    # reference: the same normals ε, x = µ + σε, autograd of ln N(x; µθ, σθ) with x fixed
    eps = torch.randn((8, 1), generator=_gen(0), dtype=DTYPE)
    td = TensorDict({"observation": obs}, [8])
    rows = []
    for i in range(8):
        dist = actor.get_dist(td[i])
        base = dist.base_dist
        x = (base.mean + base.stddev * eps[i]).detach()
        (g,) = torch.autograd.grad(base.log_prob(x).sum(), [lin.weight])
        rows.append(g.reshape(-1))
    torch.testing.assert_close(psi, torch.stack(rows), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------------------------
# populations
# --------------------------------------------------------------------------------------------


def _single_learner(policy: ActorScorePolicy, actor, i: int) -> ActorScorePolicy:
    """An ordinary adapter on learner i's parameters (a fresh copy of ``actor``)."""
    one = copy.deepcopy(actor)
    parts = policy.unflatten(policy.theta.clone())
    with torch.no_grad():
        for name, w in parts.items():
            one.get_parameter(name).copy_(w[i])
    return ActorScorePolicy(one, feature_shape=policy.feature_shape)


def test_population_of_three_equals_single_learners():
    actor = _mlp_actor(seed=2)
    torch.manual_seed(7)
    policy = ActorScorePolicy(actor, (3,), init="reset")
    d = policy.n_params
    assert policy.theta.shape == (3, d)
    assert [p.shape[0] for p in policy.parameters()] == [3] * 6  # stacked, learners lead
    th = policy.theta
    assert not torch.equal(th[0], th[1]) and not torch.equal(th[1], th[2])
    obs = _randn(3, 5, 4, seed=3)
    act = torch.randint(0, 2, (3, 5), generator=_gen(4))
    psi = policy.score(obs, act)
    lp = policy.log_prob(obs, act)
    assert psi.shape == (3, 5, d) and lp.shape == (3, 5)
    for i in range(3):
        one = _single_learner(policy, actor, i)
        torch.testing.assert_close(psi[i], one.score(obs[i], act[i]), rtol=0, atol=AUTOGRAD_TOL)
        torch.testing.assert_close(lp[i], one.log_prob(obs[i], act[i]), rtol=0, atol=AUTOGRAD_TOL)
    # one observation per learner (the per-step runner's case: one autograd pass)
    torch.testing.assert_close(
        policy.score(obs[:, 0], act[:, 0]), psi[:, 0], rtol=0, atol=AUTOGRAD_TOL
    )
    with torch.no_grad():
        a1, psi1 = policy.sample_with_score(obs[:, 0], _gen(8))
    assert a1.shape == (3,)
    torch.testing.assert_close(psi1, policy.score(obs[:, 0], a1), rtol=0, atol=AUTOGRAD_TOL)
    a, psi_a = policy.sample_with_score(obs, _gen(5))
    assert a.shape == (3, 5)
    torch.testing.assert_close(psi_a, policy.score(obs, a), rtol=0, atol=AUTOGRAD_TOL)
    assert torch.equal(policy.sample(obs, _gen(5)), a)
    # the given actor is only the template: untouched
    assert all(p.shape[0] != 3 or p.ndim == 1 for p in actor.parameters())
    # per-learner step sizes and loss_actor on the stacked parameters
    direction = _randn(3, d, seed=6)
    lr = torch.tensor([0.0, 0.1, 0.2], dtype=DTYPE)
    before = policy.theta.clone()
    policy.apply_direction_(direction, lr)
    torch.testing.assert_close(policy.theta - before, lr[:, None] * direction, rtol=0, atol=1e-15)
    policy.loss_actor(direction).backward()
    grads = torch.cat([p.grad.reshape(3, -1) for p in policy.parameters()], -1)
    torch.testing.assert_close(grads, -direction, rtol=0, atol=1e-12)


def test_population_copy_init_noise_and_torchrl_face():
    actor = _mlp_actor(seed=3, return_log_prob=True)
    p0 = ActorScorePolicy(actor, (2, 2))
    flat = torch.cat([p.detach().reshape(-1) for p in actor.parameters()])
    torch.testing.assert_close(p0.theta, flat.expand(2, 2, -1), rtol=0, atol=0)
    p1 = ActorScorePolicy(actor, (2, 2), init_noise=0.1, generator=_gen(1))
    p2 = ActorScorePolicy(actor, (2, 2), init_noise=0.1, generator=_gen(1))
    assert torch.equal(p1.theta, p2.theta)
    dev = (p1.theta - p0.theta).std()
    assert 0.08 < dev < 0.12  # 4·4610 N(0, 0.1²) draws: std within a few % of 0.1
    # the TorchRL face: the actor's own forward, vmapped over the learners
    td = TensorDict({"observation": _randn(2, 2, 6, 4, seed=2)}, [2, 2, 6])
    out = p1(td)
    assert out["action"].shape == (2, 2, 6) and out["logits"].shape == (2, 2, 6, 2)
    torch.testing.assert_close(
        out["action_log_prob"], p1.log_prob(out["observation"], out["action"]), rtol=0, atol=1e-12
    )


# --------------------------------------------------------------------------------------------
# the ScorePolicy defaults for flat-θ policies
# --------------------------------------------------------------------------------------------


def test_score_policy_default_loss_actor_and_apply_direction():
    theta = _randn(3, 2, seed=1)
    pol = SigmoidPolicy(2, population_shape=(3,), theta0=theta)
    direction = _randn(3, 2, seed=2)
    pol.loss_actor(direction).backward()
    torch.testing.assert_close(pol.theta.grad, -direction, rtol=0, atol=0)
    pol.apply_direction_(direction, 0.5)
    torch.testing.assert_close(pol.theta.detach(), theta + 0.5 * direction, rtol=0, atol=1e-15)
    lr = torch.tensor([0.0, 1.0, 2.0], dtype=DTYPE)
    pol.apply_direction_(direction, lr)
    torch.testing.assert_close(
        pol.theta.detach(), theta + (0.5 + lr[:, None]) * direction, rtol=0, atol=1e-15
    )


# --------------------------------------------------------------------------------------------
# argument checks
# --------------------------------------------------------------------------------------------


def test_bad_arguments_are_refused_naming_the_field():
    actor = _mlp_actor()
    with pytest.raises(ValueError, match=r"^actor:"):
        ActorScorePolicy(nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"^population_shape:"):
        ActorScorePolicy(actor, (0,))
    with pytest.raises(ValueError, match=r"^init:"):
        ActorScorePolicy(actor, (2,), init="zeros")
    with pytest.raises(ValueError, match=r"^init_noise:"):
        ActorScorePolicy(actor, (2,), init_noise=-1.0)
    lazy = TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["logits"])
    with pytest.raises(ValueError, match=r"^feature_shape:"):
        ActorScorePolicy(
            ProbabilisticActor(lazy, in_keys=["logits"], distribution_class=Categorical)
        )
    det = TensorDictModule(nn.Linear(4, 2), ["observation"], ["param"])
    with pytest.raises(ValueError, match=r"^actor: distribution Delta"):
        ActorScorePolicy(ProbabilisticActor(det, in_keys=["param"], distribution_class=Delta))
    policy = ActorScorePolicy(actor)
    with pytest.raises(ValueError, match=r"^observation:"):
        policy.score(torch.zeros(5, 3, dtype=DTYPE), torch.zeros(5, dtype=torch.long))
    with pytest.raises(ValueError, match=r"^action:"):
        policy.score(torch.zeros(5, 4, dtype=DTYPE), torch.zeros(5, 2, dtype=torch.long))
    with pytest.raises(ValueError, match=r"^direction:"):
        policy.loss_actor(torch.zeros(policy.n_params + 1, dtype=DTYPE))
    pop = ActorScorePolicy(actor, (2,))
    with pytest.raises(ValueError, match=r"^observation:"):
        pop.score(torch.zeros(3, 4, dtype=DTYPE), torch.zeros(3, dtype=torch.long))


def test_feature_shape_from_an_observation_spec():
    from torchrl.data import Composite, Unbounded

    lazy = TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["logits"])
    actor = ProbabilisticActor(lazy, in_keys=["logits"], distribution_class=Categorical)
    actor(TensorDict({"observation": torch.zeros(4)}, []))  # initialise the lazy layer
    spec = Composite(observation=Unbounded(shape=(5, 4)), shape=(5,))
    policy = ActorScorePolicy(actor, observation_spec=spec)
    assert policy.feature_shape == (4,)
    # float32 parameters, float64 observations: cast to the parameters' dtype
    psi = policy.score(torch.zeros(5, 4, dtype=DTYPE), torch.zeros(5, dtype=torch.long))
    assert psi.dtype == torch.float32 and psi.shape == (5, policy.n_params)


class _LocAndSharedStd(nn.Module):
    """loc = W s, scale = exp(log_std) for every action dim: a 0-dim learned parameter."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 2).to(DTYPE)
        self.log_std = nn.Parameter(torch.tensor(-0.3, dtype=DTYPE))

    def forward(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.lin(s)
        return loc, self.log_std.exp().expand_as(loc)


@pytest.mark.parametrize("pop", [(), (2,)])
def test_scalar_parameter_and_unbatched_observation(pop):
    torch.manual_seed(4)
    mod = TensorDictModule(_LocAndSharedStd(), ["observation"], ["loc", "scale"])
    actor = ProbabilisticActor(mod, in_keys=["loc", "scale"], distribution_class=IndependentNormal)
    kind = "reset" if pop else "copy"
    policy = ActorScorePolicy(actor, pop, feature_shape=(3,), init=kind)
    assert policy.parameter_names[0] == "module.0.module.log_std" and policy.n_params == 9
    obs = _randn(*pop, 6, 3, seed=1)
    act = _randn(*pop, 6, 2, seed=2)
    psi = policy.score(obs, act)
    for i in range(pop[0] if pop else 1):
        one = _single_learner(policy, actor, i) if pop else policy
        o, a = (obs[i], act[i]) if pop else (obs, act)
        ref = _autograd_scores(one.actor, o, a)
        torch.testing.assert_close(psi[i] if pop else psi, ref, rtol=0, atol=AUTOGRAD_TOL)
    if not pop:  # batch () in, ψ [d] out
        a0, psi0 = policy.sample_with_score(obs[0], _gen(3))
        assert a0.shape == (2,) and psi0.shape == (9,)
        torch.testing.assert_close(psi0, policy.score(obs[0], a0), rtol=0, atol=AUTOGRAD_TOL)
    direction = _randn(*pop, 9, seed=5)
    before = policy.theta.clone()
    policy.apply_direction_(direction, 0.1)
    torch.testing.assert_close(policy.theta - before, 0.1 * direction, rtol=0, atol=1e-15)
    policy.loss_actor(direction).backward()
    grads = torch.cat([p.grad.reshape(*pop, -1) for p in policy.parameters()], -1)
    torch.testing.assert_close(grads, -direction, rtol=0, atol=0)
