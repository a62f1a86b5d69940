"""LSLSD-PG and model-free NSG on an ordinary TorchRL ``ProbabilisticActor``, and the LSD
critic's state ``feature_map`` (issue: any actor in).

* Equivalence: a ProbabilisticActor over a bias-free ``nn.Linear(n, 1)`` with logits [u, 0] and
  a Categorical represents ``SigmoidPolicy`` exactly (π(a₀|s) = σ(θᵀφ(s)); tests/
  test_any_actor.py). Given to the loss directly (wrapped in an ``ActorScorePolicy`` by the loss),
  it must give the same estimator trajectory as the flat-θ policy through run_online over 300
  steps with the same seeds.
* The feature map: ``feature_map=None`` and an identity map are the same numbers bit for bit;
  an orthogonal map x(s) = φ(s)Q changes Ω to QᵀΩ and leaves ∇̂R / ŵ unchanged (the LSLSD
  solution and the baseline fits are equivariant under an orthogonal change of basis, the
  ridge ϱI and the minimum-norm pinv included); NSG's map gives the numbers of its
  ``lsd_observation`` keys holding the mapped features; the runner (``featurize_pair``, one
  map per step) and the Collector face (one map per slice) agree.
* A deep actor (one hidden layer) runs 200 Collector steps on ``FiniteMDPEnv`` and on
  gymnasium's ``CartPole-v1`` (random Fourier features of the 4-dim observation) with finite
  outputs, and its own parameters move; the runner runs LSLSD-PG on the adapter.
* Refusals: an exact reference with a non-``FinitePolicy`` actor (``P``), a map that does not
  give a vector, a map given twice (``lsd_feature_map``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
from test_any_actor import _deep_actor, _linear_actor, flat_and_actor_runs
from test_run_online import assert_faces_agree
from torch import nn
from torchrl.collectors import Collector

from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import LSDCritic, SigmoidPolicy
from torchrl_nsg.objectives import LSLSDPGLoss, NSGLoss
from torchrl_nsg.training import run_online, train_online

DTYPE = torch.float64
S = 4

#: ``(policy, **kwargs) -> loss``; λ > 0 and forgetting so that every term of the recursions acts
LOSSES: dict[str, Callable] = {
    "lslsd_none": lambda p, **kw: LSLSDPGLoss(p, baseline="none", lam=0.3, beta=0.99, **kw),
    "lslsd_b": lambda p, **kw: LSLSDPGLoss(p, baseline="b", lam=0.3, beta=0.99, **kw),
    "lslsd_b_star": lambda p, **kw: LSLSDPGLoss(p, baseline="b_star", lam=0.3, beta=0.99, **kw),
    "nsg_ls": lambda p, **kw: NSGLoss(p, estimator="least_squares", beta=0.99, lam=0.3, **kw),
    "nsg_ls_b": lambda p, **kw: NSGLoss(
        p, estimator="least_squares", baseline="b", beta=0.99, **kw
    ),
    "nsg_gradient": lambda p, **kw: NSGLoss(
        p, estimator="gradient", alpha_w=0.05, normalize_step=True, lam=0.3, **kw
    ),
}


def _orthogonal(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, n, dtype=DTYPE, generator=g))
    return q


class _Rotate(nn.Module):
    """x(s) = φ(s) Q (a fixed orthogonal Q buffer)."""

    def __init__(self, q: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("q", q)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.to(self.q.dtype) @ self.q


class _RandomFourier(nn.Module):
    """φ(s) = [1, √(2/D) cos(W s/scale + c)] ``[*, D + 1]``: fixed random features of a
    continuous observation ``[*, k]`` (W, c drawn once from a seeded generator)."""

    def __init__(self, scale: list[float], n_features: int, seed: int) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        k = len(scale)
        self.register_buffer("scale", torch.tensor(scale))
        self.register_buffer("W", torch.randn(k, n_features, generator=g))
        self.register_buffer("c", 2 * math.pi * torch.rand(n_features, generator=g))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs / self.scale) @ self.W + self.c
        x = math.sqrt(2.0 / self.W.shape[1]) * torch.cos(x)
        return torch.cat([torch.ones_like(x[..., :1]), x], -1)


# ----- equivalence: linear actor == SigmoidPolicy ----------------------------------------------
@pytest.mark.parametrize("name", list(LOSSES))
def test_linear_actor_equals_sigmoid_policy(name: str) -> None:
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    runs = []
    for theta, w, out, omega in flat_and_actor_runs(
        LOSSES[name], mdp, record=lambda loss: (loss.lsd_critic.omega.clone(),)
    ):
        assert not out["diverged"].any()
        runs.append((theta, w, omega))
    (theta_flat, w_flat, om_flat), (theta_actor, w_actor, om_actor) = runs
    assert (theta_flat - mdp.theta0).abs().max() > 1e-3  # it learned something
    # ψ agree to rounding (1e-16 relative, tests/test_actor_adapter.py); 300 steps of LSLSD's
    # rank-two updates and the per-slice solves accumulate it to ≤ 3e-10 relative in θ, Ω and the
    # estimates (measured). The least-squares NSG's first solves are nearly singular (ŵ reaches
    # |ŵ| ≈ 70 there with θ near θ0), which scales the rounding up to 8e-7 relative in ŵ
    # (measured): 1e-5 on its ŵ; θ, which integrates α·ŵ, and Ω still agree to 1e-8
    tol_w = 1e-5 if name.startswith("nsg_ls") else 1e-8
    torch.testing.assert_close(theta_actor, theta_flat, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(w_actor, w_flat, rtol=tol_w, atol=1e-10)
    torch.testing.assert_close(om_actor, om_flat, rtol=1e-8, atol=1e-10)


# ----- the feature map --------------------------------------------------------------------------
def _run_flat(make_loss, steps: int = 300, **kw) -> tuple[torch.Tensor, torch.Tensor, object]:
    mdp = random_mdp(S, batch_shape=(3,), generator=torch.Generator().manual_seed(3))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    policy = SigmoidPolicy(S, population_shape=(3,), theta0=mdp.theta0)
    loss = make_loss(policy, **kw)
    gen = torch.Generator().manual_seed(5)
    out = run_online(env, loss, steps=steps, lr=0.05, generator=gen, record={"w": loss.direction})
    assert not out["diverged"].any()
    return policy.theta.detach().clone(), out["w"], loss


@pytest.mark.parametrize("name", ["lslsd_b_star", "nsg_gradient"])
def test_identity_map_is_bit_for_bit(name: str) -> None:
    theta0, w0, _ = _run_flat(LOSSES[name])
    theta1, w1, loss = _run_flat(LOSSES[name], lsd_feature_map=lambda s: s)
    assert loss.lsd_critic.feature_map is not None
    torch.testing.assert_close(theta1, theta0, rtol=0, atol=0)
    torch.testing.assert_close(w1, w0, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["lslsd_none", "lslsd_b", "lslsd_b_star", "nsg_gradient"])
def test_orthogonal_map_rotates_omega_only(name: str) -> None:
    """x(s) = φ(s)Q: Ω' = QᵀΩ (so the map is applied) and the estimates are unchanged. The
    recursions differ only by the rotation's rounding (1e-16 relative per operation); 300 steps
    of LSLSD's rank-two updates (started at reciprocal condition ≥ 1e-8) keep it below 1e-8.

    Not the least-squares NSG: on this MDP its early d×d solves are so ill conditioned (ŵ reaches
    2e4 within 60 steps) that a rounding-level change of basis moves ŵ by 1e-3 relative; its map
    is checked against the ``lsd_observation`` keys instead (bit for bit, below)."""
    q = _orthogonal(S, 11)
    theta0, w0, loss0 = _run_flat(LOSSES[name])
    theta1, w1, loss1 = _run_flat(LOSSES[name], lsd_feature_map=_Rotate(q))
    tol = 1e-8
    torch.testing.assert_close(w1, w0, rtol=tol, atol=1e-9)
    torch.testing.assert_close(theta1, theta0, rtol=tol, atol=1e-9)
    om0, om1 = loss0.lsd_critic.estimate(), loss1.lsd_critic.estimate()  # [3, e, d]
    assert (om1 - om0).abs().max() > 1e-2  # a different basis gives a different Ω
    torch.testing.assert_close(om1, q.T @ om0, rtol=tol, atol=1e-9)
    # the critic's own face maps too: Ω'ᵀx(s) = Ωᵀφ(s) on every state
    phi = torch.eye(S, dtype=DTYPE).expand(3, S, S)
    torch.testing.assert_close(
        loss1.lsd_critic.lsd(phi), loss0.lsd_critic.lsd(phi), rtol=tol, atol=1e-9
    )


@pytest.mark.parametrize("estimator", ["least_squares", "gradient"])
def test_nsg_map_equals_lsd_observation_keys(estimator: str) -> None:
    """NSG's feature map on the observation == the ``lsd_observation`` keys holding the
    mapped features (the two ways to give the critic another basis), bit for bit."""
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    g = torch.randn(S, 6, dtype=DTYPE, generator=torch.Generator().manual_seed(2))
    torch.manual_seed(0)
    td = FiniteMDPEnv.from_mdp(mdp, seed=1).rollout(200, SigmoidPolicy(S, theta0=mdp.theta0))
    td["x"] = td["observation"] @ g
    td["next", "x"] = td["next", "observation"] @ g
    kw = {"estimator": estimator, "beta": 0.99, "alpha_w": 0.05, "normalize_step": True}
    by_map = NSGLoss(SigmoidPolicy(S, theta0=mdp.theta0), lsd_feature_map=lambda s: s @ g, **kw)
    by_keys = NSGLoss(
        SigmoidPolicy(S, theta0=mdp.theta0), LSDCritic(6, S, beta=by_map.lsd_critic.beta), **kw
    )
    by_keys.set_keys(lsd_observation="x", next_lsd_observation=("next", "x"))
    assert ("next", "x") in by_keys.in_keys and ("next", "x") not in by_map.in_keys
    out_map, out_keys = by_map(td.clone()), by_keys(td.clone())
    torch.testing.assert_close(out_map["nsg_estimate"], out_keys["nsg_estimate"], rtol=0, atol=0)
    torch.testing.assert_close(by_map.lsd_critic.omega, by_keys.lsd_critic.omega, rtol=0, atol=0)
    assert out_map["nsg_estimate"].abs().max() > 0


@pytest.mark.parametrize("name", ["lslsd_b_star", "nsg_ls_b", "nsg_gradient"])
def test_runner_equals_collector_with_a_map(name: str) -> None:
    """The runner maps φ(s_{t+1}) once per step (and reuses it as the next φ(s_t)), the
    Collector face maps the slice: the harness of tests/test_run_online.py (1e-10)."""
    q = _orthogonal(5, 7)  # test_run_online's S = 5
    fmap = _Rotate(q)
    _, loss = assert_faces_agree(lambda p: LOSSES[name](p, lsd_feature_map=fmap), 300)
    assert loss.lsd_critic.feature_map is fmap


# ----- deep actors ------------------------------------------------------------------------------
#: the deep-actor settings: the least-squares NSG has d = 114 here (small enough)
DEEP = ["lslsd_b_star", "nsg_ls", "nsg_gradient"]


def _collector_run(env, actor, name: str, frames: int, **kw) -> tuple[dict, torch.Tensor, object]:
    loss = LOSSES[name](actor, **kw)
    before = [p.detach().clone() for p in actor.parameters()]
    opt = torch.optim.SGD(actor.parameters(), lr=0.01)
    collector = Collector(
        env, actor, frames_per_batch=20, total_frames=frames, auto_register_policy_transforms=False
    )
    try:
        out = train_online(loss, opt, steps=frames // 20, data=collector, record=("diverged",))
    finally:
        collector.shutdown()
    moved = max(
        (p.detach() - b).abs().max() for p, b in zip(actor.parameters(), before, strict=True)
    )
    return out, moved, loss


def _check_finite(loss) -> None:
    assert torch.isfinite(loss.direction()).all()
    assert torch.isfinite(loss.lsd_critic.estimate()).all()


@pytest.mark.parametrize("name", DEEP)
def test_deep_actor_on_finite_mdp(name: str) -> None:
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    out, moved, loss = _collector_run(env, _deep_actor(S, 2), name, 200)
    assert loss.actor_network.n_params == 4 * 16 + 16 + 16 * 2 + 2
    assert not out["diverged"].any()
    _check_finite(loss)
    assert moved > 0


@pytest.mark.parametrize("name", DEEP)
def test_deep_actor_on_cartpole(name: str) -> None:
    from torchrl.envs import GymEnv

    env = GymEnv("CartPole-v1", categorical_action_encoding=True)  # float32 observations
    env.set_seed(0)
    fmap = _RandomFourier([2.4, 2.0, 0.21, 2.0], 16, seed=0)
    actor = _deep_actor(4, 2, dtype=torch.float32)
    out, moved, loss = _collector_run(env, actor, name, 200, lsd_feature_map=fmap)
    assert loss.lsd_critic.n_features == 17 and loss.lsd_critic.feature_map is fmap
    assert not out["diverged"].any()
    _check_finite(loss)
    if name == "nsg_ls":
        # CartPole pays r = 1 on every step: read as continuing (a reset is one more
        # transition), R = 1 whatever the policy and ∇R = 0. The mean-centred regression
        # target r − R̂ is then exactly 0 (R̂ = Σβᵏ·1 / Σβᵏ, the same sums), so ŵ = 0 exactly
        assert loss.direction().abs().max() == 0 and moved == 0
    else:  # LSLSD-PG's baseline fit and NSG's first gradient step (R̂ = 0 before data) move θ
        assert moved > 0


def test_runner_lslsd_on_the_adapter() -> None:
    """run_online with LSLSD-PG on a deep actor (ψ by torch.func per step) and a feature map."""
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    actor = _deep_actor(S, 2)
    before = [p.detach().clone() for p in actor.parameters()]
    loss = LOSSES["lslsd_b_star"](actor, lsd_feature_map=_Rotate(_orthogonal(S, 3)))
    gen = torch.Generator().manual_seed(5)
    out = run_online(env, loss, steps=200, lr=0.05, generator=gen, record={"w": loss.direction})
    assert not out["diverged"].any()
    assert torch.isfinite(out["w"]).all() and out["w"][-1].abs().max() > 0
    moved = max(
        (p.detach() - b).abs().max() for p, b in zip(actor.parameters(), before, strict=True)
    )
    assert moved > 0


# ----- refusals ---------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [LSLSDPGLoss, NSGLoss])
def test_exact_reference_needs_a_finite_policy(cls) -> None:
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    actor = _linear_actor(mdp.theta0)
    with pytest.raises(ValueError, match=r"^P: an exact reference .* FinitePolicy"):
        cls(actor, P=mdp.P, R=mdp.R, features=mdp.features)
    loss = cls(actor)
    with pytest.raises(ValueError, match=r"^P: .*ActorScorePolicy"):
        loss.set_exact_reference(mdp.P, mdp.R, mdp.features)


@pytest.mark.parametrize("cls", [LSLSDPGLoss, NSGLoss])
def test_feature_map_refusals(cls) -> None:
    policy = SigmoidPolicy(S)
    with pytest.raises(ValueError, match=r"^lsd_feature_map: expected a callable"):
        cls(policy, lsd_feature_map=3)
    with pytest.raises(ValueError, match=r"^lsd_feature_map: must map an observation"):
        cls(policy, lsd_feature_map=lambda s: s.sum())
    critic = LSDCritic(S, S, feature_map=lambda s: s)
    with pytest.raises(ValueError, match=r"^lsd_feature_map: the given lsd_critic"):
        cls(policy, critic, lsd_feature_map=lambda s: s)
    with pytest.raises(ValueError, match=r"^feature_map: expected a callable"):
        LSDCritic(S, S, feature_map="identity")
