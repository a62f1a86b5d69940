"""Every score-based loss on an ordinary TorchRL ``ProbabilisticActor`` (issue: any actor in).

* Equivalence: a ProbabilisticActor over a bias-free ``nn.Linear(n, 1)`` with logits [u, 0] and
  a Categorical represents ``SigmoidPolicy`` exactly (π(a₀|s) = σ(θᵀφ(s))). Given to a loss
  directly (the loss wraps it in an ``ActorScorePolicy`` itself), it must give the same
  estimator trajectory as the flat-θ policy, to 1e-8, through run_online over 300 steps with the
  same seeds (ψ agree to rounding, the θ updates too; 1e-8 relative leaves room for the
  accumulated rounding of 300 steps).
* A deep actor (one hidden layer) runs 200 Collector steps on ``FiniteMDPEnv`` and on
  gymnasium's ``CartPole-v1`` with finite outputs, and its own parameters move.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.collectors import Collector
from torchrl.modules import ProbabilisticActor

from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import ActorScorePolicy, SigmoidPolicy
from torchrl_nsg.objectives import (
    ExtendedNTDLoss,
    GPOMDPLoss,
    KimuraACLoss,
    KondaActorCriticLoss,
    NACLoss,
    NTDLoss,
)
from torchrl_nsg.training import run_online, train_online

DTYPE = torch.float64
S = 4

#: the losses (factory of ``policy -> loss``) run on both kinds of actor.
LOSSES: dict[str, Callable] = {
    "ntd": lambda p: NTDLoss(p, gamma=0.9, lam_w=0.5, beta=0.99, alpha_w=0.05),
    "ntd_ls": lambda p: NTDLoss(p, gamma=0.9, estimator="least_squares"),
    "extended_ntd": lambda p: ExtendedNTDLoss(p, gamma=0.9, alpha_w=0.05, alpha_b=0.01),
    "nac": lambda p: NACLoss(p, gamma=0.9, lam=0.5, beta=0.99, update_every=20),
    "kimura_ac": lambda p: KimuraACLoss(p, gamma=0.9, lam=0.5),
    "gpomdp": lambda p: GPOMDPLoss(p, gamma=0.9, baseline="value"),
    "konda_ac": lambda p: KondaActorCriticLoss(p, gamma=0.9, lam_w=0.5),
}


class _AppendZero(nn.Module):
    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return torch.cat([u, torch.zeros_like(u)], -1)


def _linear_actor(theta: torch.Tensor) -> ProbabilisticActor:
    lin = nn.Linear(theta.shape[-1], 1, bias=False).to(DTYPE)
    with torch.no_grad():
        lin.weight.copy_(theta.reshape(1, -1))
    mod = TensorDictModule(nn.Sequential(lin, _AppendZero()), ["observation"], ["logits"])
    return ProbabilisticActor(mod, in_keys=["logits"], distribution_class=Categorical)


def _deep_actor(n_in: int, n_act: int, seed: int = 0, dtype=DTYPE) -> ProbabilisticActor:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(n_in, 16), nn.Tanh(), nn.Linear(16, n_act)).to(dtype)
    mod = TensorDictModule(net, ["observation"], ["logits"])
    return ProbabilisticActor(
        mod, in_keys=["logits"], distribution_class=Categorical, return_log_prob=True
    )


def flat_and_actor_runs(make_loss, mdp, record: Callable | None = None) -> list[tuple]:
    """The same 300 runner steps on ``mdp`` by the loss ``make_loss`` builds on a
    ``SigmoidPolicy`` and on the equal linear ``ProbabilisticActor`` (which the loss wraps
    itself): per face ``(θ, recorded directions, run_online's output, *record(loss))``; checks
    that the actor face's direction lands on the actor's own weight."""
    runs = []
    for kind in ("flat", "actor"):
        env = FiniteMDPEnv.from_mdp(mdp, seed=1)
        if kind == "flat":
            policy = SigmoidPolicy(S, theta0=mdp.theta0)
            loss = make_loss(policy)
        else:
            actor = _linear_actor(mdp.theta0)
            loss = make_loss(actor)  # the loss wraps the actor itself
            policy = loss.actor_network
            assert isinstance(policy, ActorScorePolicy)
        gen = torch.Generator().manual_seed(5)
        out = run_online(env, loss, steps=300, lr=0.05, generator=gen, record={"w": loss.direction})
        extra = tuple(record(loss)) if record is not None else ()
        runs.append((policy.theta.detach().clone(), out["w"], out, *extra))
        if kind == "actor":  # the direction went to the actor's own weight
            torch.testing.assert_close(
                actor.module[0].module[0].weight.detach().reshape(-1), runs[-1][0]
            )
    return runs


@pytest.mark.parametrize("name", list(LOSSES))
def test_linear_actor_equals_sigmoid_policy(name: str) -> None:
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    runs = [r[:2] for r in flat_and_actor_runs(LOSSES[name], mdp)]
    (theta_flat, w_flat), (theta_actor, w_actor) = runs
    assert (theta_flat - mdp.theta0).abs().max() > 1e-3  # it learned something
    # relative; the least-squares estimates' early, nearly singular solves (condition numbers
    # ~1e6 before every state is visited) scale the ψ rounding (1e-16) up to ~1e-8 in ŵ
    tol = 1e-6 if name in ("ntd_ls", "nac") else 1e-8
    torch.testing.assert_close(theta_actor, theta_flat, rtol=tol, atol=1e-10)
    torch.testing.assert_close(w_actor, w_flat, rtol=tol, atol=1e-10)


def _collector_run(env, actor, name: str, frames: int) -> tuple[dict, torch.Tensor]:
    loss = LOSSES[name](actor)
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
    return out, moved


@pytest.mark.parametrize("name", ["ntd", "kimura_ac", "gpomdp", "konda_ac", "extended_ntd", "nac"])
def test_deep_actor_on_finite_mdp(name: str) -> None:
    mdp = random_mdp(S, generator=torch.Generator().manual_seed(3))
    env = FiniteMDPEnv.from_mdp(mdp, seed=1)
    out, moved = _collector_run(env, _deep_actor(S, 2), name, 200)
    assert not out["diverged"].any()
    assert moved > 0


@pytest.mark.parametrize("name", ["ntd", "gpomdp"])
def test_deep_actor_on_cartpole(name: str) -> None:
    from torchrl.envs import GymEnv

    env = GymEnv("CartPole-v1", categorical_action_encoding=True)  # float32 observations
    env.set_seed(0)
    out, moved = _collector_run(env, _deep_actor(4, 2, dtype=torch.float32), name, 200)
    assert not out["diverged"].any()
    assert moved > 0
