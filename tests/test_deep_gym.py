"""The deep-policy benchmark (torchrl_nsg/gym_learners.py, torchrl_nsg/experiments/deep_gym.py,
trainers/deep_gym.py): every algorithm trains on gymnasium's CartPole through a Collector, NTD
moves the actor's own parameters by exactly lr·ŵ, the measures on known episode records, the
configs compose, bad values are refused naming the field, and the run cache keeps its file
names."""

from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

import pytest
import torch

from torchrl_nsg.episodic import curve, final_return, frames_to_threshold
from torchrl_nsg.experiments.deep_gym import (
    DeepGymConfig,
    DeepGymLoggerConfig,
    SweepConfig,
    check_builds,
    run,
    sweep_score,
)
from torchrl_nsg.gym_learners import (
    ALGORITHMS,
    DeepAlgoConfig,
    GymTaskConfig,
    RunResult,
    build,
    train_one,
)
from torchrl_nsg.modules import RandomFourierFeatures
from torchrl_nsg.training import train_online

CONF = Path(__file__).parents[1] / "conf"
CARTPOLE = {"env_id": "CartPole-v1", "threshold": 475.0, "obs_scale": [2.4, 3.0, 0.21, 3.5]}

#: small batches so that a few hundred frames give several updates of every algorithm
SMALL = {
    "a2c": {"frames_per_batch": 32, "lr": 1e-3},
    "ppo": {"frames_per_batch": 64, "epochs": 2, "minibatches": 2, "lr": 1e-3},
    "ntd": {"frames_per_batch": 16, "lr": 3e-3, "critic_features": 32},
    "extended_ntd": {"frames_per_batch": 16, "lr": 3e-3, "critic_features": 32},
    "lslsd_pg": {"frames_per_batch": 16, "lr": 1e-3, "optimizer": "adam", "lsd_features": 8},
    "nsg": {"frames_per_batch": 16, "lr": 0.3, "lsd_features": 8},
}


def _params(actor) -> list[torch.Tensor]:
    return [p.detach().clone() for p in actor.parameters()]


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_each_algorithm_trains_a_few_hundred_cartpole_frames(algo):
    """192 frames of CartPole-v1 (a random-ish policy ends an episode every ~20 steps, so
    several episodes finish): finite returns of at least 5 (the pole cannot fall faster) and at
    most 192, finite parameters that moved, the frames counted exactly."""
    task = GymTaskConfig(frames=192, seeds=[0], **CARTPOLE)
    acfg = DeepAlgoConfig(algo=algo, **SMALL[algo])
    env, actor, *_ = build(task, acfg, 0, acfg.lr)  # the run's initial actor (same seed)
    before = torch.cat([p.detach().flatten() for p in actor.parameters()])
    env.close()
    res = train_one(task, acfg, 0, acfg.lr)
    assert res.frames == 192
    assert not res.diverged
    assert res.episode_returns.numel() >= 3
    assert torch.isfinite(res.episode_returns).all()
    assert (res.episode_returns >= 5).all() and (res.episode_returns <= 192).all()
    # the episode ends are increasing frame counts within the run
    assert (res.episode_frames.diff() > 0).all() and int(res.episode_frames[-1]) <= 192
    assert torch.isfinite(res.final_actor).all()
    assert float((res.final_actor - before).abs().max()) > 1e-6


@pytest.mark.parametrize("algo", ["ntd", "ppo", "lslsd_pg", "nsg"])
def test_one_vectorised_env_equals_the_plain_env_bit_for_bit(algo):
    """The vectorised path (gymnasium's SyncVectorEnv through GymWrapper, batch [1, T]) with
    one env runs the same episodes and ends at the same actor, bit for bit, as the plain
    GymEnv (batch [T]): the same env seed, the same draws, the same arithmetic."""
    task = GymTaskConfig(frames=128, seeds=[0], **CARTPOLE)
    acfg = DeepAlgoConfig(algo=algo, **SMALL[algo])
    plain = train_one(task, acfg, 3, acfg.lr)
    vec = train_one(task, acfg, 3, acfg.lr, vectorized=True)
    assert torch.equal(plain.final_actor, vec.final_actor)
    assert torch.equal(plain.episode_frames, vec.episode_frames)
    assert torch.equal(plain.episode_returns, vec.episode_returns)


def test_vectorised_envs_keep_one_trace_per_chain_and_average_the_increments():
    """Three CartPole envs, one shared actor. A run: the batch is [3, T], every env runs its own
    episodes (each at least 5 steps long), frames are counted exactly. One step of the three
    chains from the initial state (ŵ = 0, V̂ = 0, so δ_c = r_c = 1; λ_w = 0, so z_c = ψ_c): NTD
    keeps one trace per chain (z_w is [3, d], each chain's own ψ_c) and ŵ becomes α_w times the
    mean over the chains of δ_c ψ_c — the increments averaged, not summed."""
    from torchrl.collectors import Collector

    from torchrl_nsg.objectives.common import read_slice

    task = GymTaskConfig(frames=96, seeds=[0], **CARTPOLE)
    small = {"lr": 3e-3, "critic_features": 32, "normalize_step": False, "alpha_w": 0.01}
    acfg = DeepAlgoConfig(algo="ntd", num_envs=3, frames_per_batch=48, **small)
    res = train_one(task, acfg, 1, acfg.lr)
    assert res.frames == 96 and not res.diverged
    assert res.episode_returns.numel() >= 3 and (res.episode_returns >= 5).all()
    assert (res.episode_frames.diff() >= 0).all() and int(res.episode_frames[-1]) <= 96

    one = DeepAlgoConfig(algo="ntd", num_envs=3, frames_per_batch=3, **small)
    env, actor, loss, _, _ = build(task, one, 1, one.lr)
    collector = Collector(
        env, actor, frames_per_batch=3, total_frames=3, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (3, 1)
    (tr,) = read_slice(batch, loss.tensor_keys, loss.actor_network, loss.w.dtype)
    psi = tr.score  # [3, d]: each chain's own score
    assert not (torch.equal(psi[0], psi[1]) and torch.equal(psi[1], psi[2]))
    assert torch.equal(loss.w, torch.zeros_like(loss.w))
    loss(batch)
    torch.testing.assert_close(loss.z_w, psi, rtol=0, atol=0)
    torch.testing.assert_close(loss.w, 0.01 * psi.mean(0), rtol=1e-6, atol=1e-9)


def test_anneal_lr_moves_the_actor_by_the_annealed_step():
    """``anneal_lr``: the k-th of K updates uses lr·(1 − k/K) (logged as ``lr``), so the run
    differs from the plain one; without it every update logs the configured lr."""

    class Scalars:
        def __init__(self) -> None:
            self.lr: list[float] = []

        def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
            if name.endswith("/lr"):
                self.lr.append(value)

    task = GymTaskConfig(frames=64, seeds=[0], **CARTPOLE)
    plain = DeepAlgoConfig(algo="ntd", **SMALL["ntd"])
    annealed = DeepAlgoConfig(algo="ntd", **SMALL["ntd"], anneal_lr=True)
    logs = Scalars(), Scalars()
    a = train_one(task, plain, 0, plain.lr, logger=logs[0])
    b = train_one(task, annealed, 0, annealed.lr, logger=logs[1])
    assert not torch.equal(a.final_actor, b.final_actor)
    K = 64 // SMALL["ntd"]["frames_per_batch"]
    assert logs[0].lr == [plain.lr] * K
    assert logs[1].lr == pytest.approx([annealed.lr * (1 - k / K) for k in range(K)], rel=1e-12)


def test_same_initial_actor_for_every_algorithm():
    task = GymTaskConfig(frames=16, seeds=[0], **CARTPOLE)
    first = None
    for algo in sorted(ALGORITHMS):
        acfg = DeepAlgoConfig(algo=algo, **SMALL[algo])
        env, actor, *_ = build(task, acfg, 3, acfg.lr)
        p = torch.cat([q.detach().flatten() for q in actor.parameters()])
        env.close()
        if first is None:
            first = p
        assert torch.equal(p, first), algo


@pytest.mark.parametrize("algo", ["ntd", "extended_ntd"])
def test_ntd_through_the_adapter_moves_the_actor_by_lr_times_w(algo):
    """One collected slice, one update: every parameter of the actor (the Collector's own
    policy) moves by exactly lr·ŵ (SGD on loss_actor = −⟨θ, ŵ⟩), ŵ is non-zero, and the
    critic learned (v ≠ 0)."""
    from torchrl.collectors import Collector

    task = GymTaskConfig(frames=64, seeds=[0], **CARTPOLE)
    acfg = DeepAlgoConfig(algo=algo, **SMALL[algo])
    lr = 0.05
    env, actor, loss, opt, update = build(task, acfg, 0, lr)
    torch.manual_seed(0)
    collector = Collector(
        env, actor, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (16,)
    before = _params(actor)
    train_online(loss, opt, steps=1, data=[batch], record=(), **update)
    w = loss.w.detach().clone()
    assert w.shape == (loss.actor_network.n_params,) and float(w.norm()) > 0
    parts = loss.actor_network.unflatten(w)
    for (name, p), b in zip(actor.named_parameters(), before, strict=True):
        expect = b + lr * parts[name]
        # float32 parameters: one rounding of b + lr·w
        torch.testing.assert_close(p.detach(), expect, rtol=1e-6, atol=1e-7)
    assert float(loss.value_critic.v.norm()) > 0


def test_measures_on_a_known_episode_record():
    """Returns 10, 20, …, 60 ending at frames 10, 30, 60, 100, 150, 210; window 2."""
    res = RunResult(
        torch.tensor([10, 30, 60, 100, 150, 210]),
        torch.tensor([10.0, 20.0, 30.0, 40.0, 50.0, 60.0], dtype=torch.float64),
        frames=220,
        wall_s=1.0,
    )
    c = curve(res, torch.tensor([5, 10, 59, 60, 220]), window=2)
    assert math.isnan(c[0])
    torch.testing.assert_close(c[1:], torch.tensor([10.0, 15.0, 25.0, 55.0], dtype=torch.float64))
    assert frames_to_threshold(res, 35.0, window=2) == 100  # (30 + 40) / 2 first ≥ 35
    assert frames_to_threshold(res, 15.0, window=2) == 30
    assert frames_to_threshold(res, 60.0, window=2) is None  # best mean is 55
    assert final_return(res, window=2) == 55.0


def test_random_fourier_features():
    """φ = [1, √(2/D) cos(W s/scale + c)]: the constant, the scaling, E‖φ_rff‖² = 1."""
    gen = torch.Generator().manual_seed(0)
    phi = RandomFourierFeatures(4, 2000, bandwidth=0.5, scale=[2.0, 1.0, 1.0, 1.0], generator=gen)
    s = torch.randn(3, 4)
    f = phi(s)
    assert f.shape == (3, 2001) and phi.n_out == 2001
    assert torch.equal(f[:, 0], torch.ones(3))
    x = s / torch.tensor([2.0, 1.0, 1.0, 1.0])
    expect = math.sqrt(2 / 2000) * torch.cos(x @ phi.W.T + phi.c)
    torch.testing.assert_close(f[:, 1:], expect)
    # cos² averages 1/2 over the random phases: ‖φ_rff‖² = 1 ± ~3/√2000
    assert abs(float((f[:, 1:] ** 2).sum(-1).mean()) - 1.0) < 0.1
    raw = RandomFourierFeatures(4, 0)(s)
    torch.testing.assert_close(raw, torch.cat([torch.ones(3, 1), s], -1))


def _compose(name: str) -> DeepGymConfig:
    return _compose_overrides(name, [])


def _compose_overrides(name: str, overrides: list[str]) -> DeepGymConfig:
    from hydra import compose, initialize_config_dir
    from hydra.core.config_store import ConfigStore

    from torchrl_nsg.config import to_dataclass

    ConfigStore.instance().store(name="base_deep_gym", node=DeepGymConfig)
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        return to_dataclass(compose(config_name=name, overrides=overrides), DeepGymConfig)


def _episodic_batch(T: int, done_at: list[int], seed: int = 0):
    """A CartPole-shaped slice ``[T]`` with episode ends at ``done_at`` (observations as
    distinct numbers, so each can be traced)."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[done_at] = True
    return TensorDict(
        {
            "observation": torch.randn(T, 4, generator=g),
            "action": torch.randint(0, 2, (T,), generator=g),
            "next": {
                "observation": torch.randn(T, 4, generator=g),
                "reward": torch.rand(T, 1, generator=g),
                "done": done,
            },
        },
        batch_size=[T],
    )


def test_gamma_free_learners_read_the_task_as_one_continuing_chain():
    """After an episode end the chain has one more transition, final observation → the next
    row's (reset) observation, with reward ``reset_reward`` and ψ = 0; an end at a batch's last
    frame opens the next batch. NSG's R̂ (plain mean, ``mean_forgetting = 1``) is then the
    mean reward of that chain: (Σ r + resets · reset_reward) / (frames + resets)."""
    task = GymTaskConfig(frames=16, seeds=[0], **CARTPOLE)
    options = {"mean_forgetting": 1.0}
    acfg = DeepAlgoConfig(algo="nsg", reset_reward=-0.5, options=options, **SMALL["nsg"])
    env, _, chain, _, _ = build(task, acfg, 0, acfg.lr)
    env.close()
    b1, b2 = _episodic_batch(6, [1, 5], 1), _episodic_batch(6, [3], 2)
    trs = chain.transitions(b1)
    assert len(trs) == 6 + 1  # the end at frame 5 waits for the next batch
    reset = trs[2]
    assert torch.equal(reset.observation, b1["next", "observation"][1])
    assert torch.equal(reset.next_observation, b1["observation"][2])
    assert float(reset.reward) == -0.5 and not reset.score.any()
    assert all(tr.score.any() for i, tr in enumerate(trs) if i != 2)
    trs2 = chain.transitions(b2)
    assert len(trs2) == 1 + 6 + 1
    assert torch.equal(trs2[0].observation, b1["next", "observation"][5])
    assert torch.equal(trs2[0].next_observation, b2["observation"][0])
    # R̂ on a fresh learner after the two updates
    env, _, chain, opt, update = build(task, acfg, 0, acfg.lr)
    env.close()
    train_online(chain, opt, steps=2, data=[b1, b2], record=(), **update)
    rewards = torch.cat([b1["next", "reward"], b2["next", "reward"]]).double().sum()
    n_resets = 3
    want = (float(rewards) - 0.5 * n_resets) / (12 + n_resets)
    assert float(chain.loss.reward_estimate()) == pytest.approx(want, rel=1e-6)
    assert chain.reset_transitions == n_resets


def test_gamma_free_learner_of_two_chains_queues_each_chains_resets():
    """Two envs, one LSLSD-PG learner (``chain_shape = (2,)``, no baseline: each chain's
    statistics and LSD critic are its own). Batch 1 ends an episode of chain 0 mid-batch:
    chain 0 has T + 1 transitions, chain 1 T, so T steps are fed and chain 0's last one waits
    (``queued_transitions`` 1). Batch 2 ends one of chain 1: both have T + 1, nothing waits.
    Then every chain's statistics, Ω and estimate equal those of a one-chain learner fed that
    chain alone, and the two-chain direction is the mean of the two."""
    task = GymTaskConfig(frames=16, seeds=[0], **CARTPOLE)
    T, NONE = 6, {"baseline": "none"}
    two = DeepAlgoConfig(
        algo="lslsd_pg",
        num_envs=2,
        **{**SMALL["lslsd_pg"], "frames_per_batch": 2 * T},
        options=NONE,
    )
    env, _, chain, _, _ = build(task, two, 0, two.lr)
    env.close()
    b1 = torch.stack([_episodic_batch(T, [2], 1), _episodic_batch(T, [], 2)])
    b2 = torch.stack([_episodic_batch(T, [], 3), _episodic_batch(T, [4], 4)])
    out1 = chain(b1)
    assert int(out1["queued_transitions"]) == 1 and int(out1["reset_transitions"]) == 1
    assert int(chain.loss.steps) == T
    out2 = chain(b2)
    assert int(out2["queued_transitions"]) == 0 and int(out2["reset_transitions"]) == 2
    assert int(chain.loss.steps) == 2 * T + 1
    one = DeepAlgoConfig(algo="lslsd_pg", **SMALL["lslsd_pg"], options=NONE)
    for c in range(2):
        env, _, single, _, _ = build(task, one, 0, one.lr)
        env.close()
        single(b1[c])
        single(b2[c])
        # float32 statistics: the batched two-chain ops round apart from the one-chain ones
        torch.testing.assert_close(chain.loss.K[c], single.loss.K, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(
            chain.loss.lsd_critic.omega[c], single.loss.lsd_critic.omega, rtol=1e-4, atol=1e-5
        )
        if c == 0:
            w0 = single.loss.direction().clone()
    torch.testing.assert_close(
        chain.loss.direction(), (w0 + single.loss.direction()) / 2, rtol=1e-4, atol=1e-6
    )
    with pytest.raises(ValueError, match=r"^batch: .*2 chains"):
        chain(b1[0])


def test_gamma_free_learner_moves_the_actor_by_lr_times_its_direction():
    """SGD (NSG) moves every actor parameter by lr · direction, and LSLSD-PG's direction is
    the loss's own ∇̂R after the chain's transitions."""
    task = GymTaskConfig(frames=16, seeds=[0], **CARTPOLE)
    b = _episodic_batch(8, [3])
    for algo in ("nsg", "lslsd_pg"):
        acfg = DeepAlgoConfig(algo=algo, **{**SMALL[algo], "optimizer": "sgd", "lr": 0.05})
        env, actor, chain, opt, update = build(task, acfg, 0, acfg.lr)
        env.close()
        before = _params(actor)
        train_online(chain, opt, steps=1, data=[b], record=(), **update)
        w = chain.loss.direction().detach().clone()
        assert float(w.norm()) > 0 and torch.isfinite(w).all()
        parts = chain.policy.unflatten(w)
        for (name, p), q in zip(actor.named_parameters(), before, strict=True):
            torch.testing.assert_close(p.detach(), q + 0.05 * parts[name], rtol=1e-6, atol=1e-7)


def test_the_configs_compose():
    """Default: reduced (CartPole only, every algorithm, 2 seeds); full: the stated budgets on
    8 envs."""
    cfg = _compose("deep_gym")
    assert list(cfg.envs) == ["cartpole"]
    assert cfg.envs["cartpole"].seeds == [0, 1]
    assert {a.algo for a in cfg.algos.values()} == set(ALGORITHMS)
    full = _compose("deep_gym/full")
    budgets = {k: (v.env_id, v.frames, len(v.seeds)) for k, v in full.envs.items()}
    assert budgets == {
        "cartpole": ("CartPole-v1", 100_000, 3),
        "acrobot": ("Acrobot-v1", 150_000, 3),
        "pendulum": ("Pendulum-v1", 200_000, 3),
    }
    assert full.sweep.enabled and all(len(a.lr_sweep) >= 2 for a in full.algos.values())
    # every algorithm has the same frame budget on a given env: frames are the env's
    assert {a.algo for a in full.algos.values()} == set(ALGORITHMS)
    # every algorithm on 8 envs, the streaming recursions' steps 8 times the one-env ones
    assert {a.num_envs for a in full.algos.values()} == {8}
    one = _compose("deep_gym")
    for name in ("ntd", "extended_ntd"):
        assert full.algos[name].alpha_v == pytest.approx(8 * one.algos[name].alpha_v)
    assert full.algos["ntd"].alpha_w == pytest.approx(8 * one.algos["ntd"].alpha_w)


#: run-cache file names of shipped configs' runs: (config, env, algorithm, seed, lr of a sweep run
#: or None for a table run, the file name). A change of ``run_key`` or of a config's fields'
#: defaults that changes them makes every finished run of a benchmark's cache a miss.
PINNED_RUNS = [
    ("deep_gym", "cartpole", "a2c", 0, None, "CartPole-v1__a2c__seed0__1506adc7bdd370cb.pt"),
    ("deep_gym", "cartpole", "ppo", 0, None, "CartPole-v1__ppo__seed0__7cd0f4a79501b80b.pt"),
    ("deep_gym", "cartpole", "ntd", 0, None, "CartPole-v1__ntd__seed0__70df85de4286ad25.pt"),
    (
        "deep_gym",
        "cartpole",
        "extended_ntd",
        0,
        None,
        "CartPole-v1__extended_ntd__seed0__b281a38b47e489d7.pt",
    ),
    (
        "deep_gym",
        "cartpole",
        "lslsd_pg",
        0,
        None,
        "CartPole-v1__lslsd_pg__seed0__1343b78ee03b9309.pt",
    ),
    ("deep_gym", "cartpole", "nsg", 0, None, "CartPole-v1__nsg__seed0__70909aaa79583244.pt"),
    (
        "deep_gym/full",
        "cartpole",
        "ppo",
        100,
        0.003,
        "CartPole-v1__ppo__seed100__3fcd3f84b9710621.pt",
    ),
    ("deep_gym/full", "acrobot", "nsg", 100, 1.0, "Acrobot-v1__nsg__seed100__f0fc1bca9f71c41d.pt"),
    (
        "deep_gym/full",
        "cartpole",
        "extended_ntd",
        0,
        None,
        "CartPole-v1__extended_ntd__seed0__88bc2ad1b6ac9662.pt",
    ),
    (
        "deep_gym/full",
        "pendulum",
        "lslsd_pg",
        0,
        None,
        "Pendulum-v1__lslsd_pg__seed0__6509ecb69c61b875.pt",
    ),
]


@pytest.mark.parametrize(("config", "env", "algo", "seed", "lr", "name"), PINNED_RUNS)
def test_run_cache_file_names_of_the_shipped_configs_are_pinned(
    tmp_path, monkeypatch, config, env, algo, seed, lr, name
):
    """A table run (the env's frames) or a sweep run (``sweep.frames_fraction`` of them) of
    ``conf/<config>.yaml`` goes through the run cache into the file pinned here: the same
    configs keep their finished runs across changes of the code around them."""
    import torchrl_nsg.experiments.deep_gym as dg

    cfg = _compose(config)
    task, acfg = cfg.envs[env], cfg.algos[algo]
    kw = {} if lr is None else {"frames": round(task.frames * cfg.sweep.frames_fraction)}
    empty = RunResult(torch.zeros(0, dtype=torch.long), torch.zeros(0), 0, 0.0)
    monkeypatch.setattr(dg, "train_one", lambda *args, **kwargs: empty)
    dg._train(cfg, task, acfg, seed, acfg.lr if lr is None else lr, None, "", tmp_path, **kw)
    assert [p.name for p in tmp_path.iterdir()] == [name]


@pytest.mark.parametrize("algo", ["ntd", "extended_ntd", "nsg"])
def test_stable_defaults_and_their_faithful_configs(algo):
    """The LMS-type estimators' default configs bound the gain (max_gain = 1); ``<algo>_faithful``
    (``'+deep_gym/algo@algos.<algo>_faithful=<algo>_faithful'``) is the same setting with the
    thesis's recursion (max_gain null) and nothing else changed but its legend."""
    from dataclasses import asdict

    cfg = _compose_overrides("deep_gym", [f"+deep_gym/algo@algos.{algo}_faithful={algo}_faithful"])
    stable, faithful = asdict(cfg.algos[algo]), asdict(cfg.algos[f"{algo}_faithful"])
    assert stable["max_gain"] == 1.0 and faithful["max_gain"] is None
    diff = {k for k in stable if stable[k] != faithful[k]}
    assert diff == {"max_gain", "label"}


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: GymTaskConfig(frames=0), "frames"),
        (lambda: GymTaskConfig(seeds=[]), "seeds"),
        (lambda: GymTaskConfig(seeds=[1, 1]), "seeds"),
        (lambda: GymTaskConfig(seeds=[-1]), "seeds[0]"),
        (lambda: GymTaskConfig(threshold=math.nan), "threshold"),
        (lambda: GymTaskConfig(obs_scale=[1.0, 0.0]), "obs_scale[1]"),
        (lambda: GymTaskConfig(reward_scale=0.0), "reward_scale"),
        (lambda: DeepAlgoConfig(algo="sac"), "algo"),
        (lambda: DeepAlgoConfig(lr=0.0), "lr"),
        (lambda: DeepAlgoConfig(lr_sweep=[1e-3, -1.0]), "lr_sweep[1]"),
        (lambda: DeepAlgoConfig(frames_per_batch=0), "frames_per_batch"),
        (lambda: DeepAlgoConfig(gamma=1.0), "gamma"),
        (lambda: DeepAlgoConfig(frames_per_batch=100, minibatches=3), "minibatches"),
        (lambda: DeepAlgoConfig(clip_epsilon=0.0), "clip_epsilon"),
        (lambda: DeepAlgoConfig(loss_critic_type="huber"), "loss_critic_type"),
        (lambda: DeepAlgoConfig(lam_w=1.5), "lam_w"),
        (lambda: DeepAlgoConfig(alpha_w=0.0), "alpha_w"),
        (lambda: DeepAlgoConfig(critic_features=-1), "critic_features"),
        (lambda: DeepAlgoConfig(optimizer="rmsprop"), "optimizer"),
        (lambda: DeepAlgoConfig(lsd_features=-1), "lsd_features"),
        (lambda: DeepAlgoConfig(lsd_bandwidth=0.0), "lsd_bandwidth"),
        (lambda: DeepAlgoConfig(reset_reward=math.inf), "reset_reward"),
        (lambda: DeepAlgoConfig(num_envs=0), "num_envs"),
        (lambda: DeepAlgoConfig(anneal_lr="yes"), "anneal_lr"),
        (lambda: DeepAlgoConfig(algo="ppo", max_gain=1.0), "max_gain"),
        (lambda: DeepAlgoConfig(algo="lslsd_pg", max_gain=1.0), "max_gain"),
        (lambda: DeepAlgoConfig(frames_per_batch=16, num_envs=3), "num_envs"),
        (lambda: SweepConfig(seeds=[]), "sweep.seeds"),
        (lambda: SweepConfig(frames_fraction=0.0), "sweep.frames_fraction"),
        (lambda: DeepGymLoggerConfig(backend="stdout"), "logger.backend"),
        (lambda: DeepGymConfig(), "envs"),
        (lambda: DeepGymConfig(envs={"c": GymTaskConfig()}), "algos"),
        (
            lambda: DeepGymConfig(
                envs={"c": GymTaskConfig(seeds=[0, 100])},
                algos={"ppo": DeepAlgoConfig()},
                sweep=SweepConfig(seeds=[100]),
            ),
            "sweep.seeds",
        ),
    ],
)
def test_bad_values_are_refused_naming_the_field(make, field):
    with pytest.raises(ValueError, match="^" + re.escape(field) + ": "):
        make()


@pytest.mark.parametrize("backend", ["tensorboard", "wandb", "mlflow"])
def test_optional_logger_backends_need_their_package(backend):
    if importlib.util.find_spec(backend) is not None:
        assert DeepGymLoggerConfig(backend=backend).backend == backend
    else:
        with pytest.raises(ValueError, match=rf"^logger.backend: '{backend}' needs the"):
            DeepGymLoggerConfig(backend=backend)


def test_bad_estimator_option_is_refused_before_any_run():
    cfg = DeepGymConfig(
        envs={"cartpole": GymTaskConfig(frames=16, seeds=[0], **CARTPOLE)},
        algos={"ntd": DeepAlgoConfig(algo="ntd", **SMALL["ntd"], options={"iota": "x"})},
    )
    with pytest.raises(ValueError, match=r"^algos\.ntd\.iota: "):
        check_builds(cfg)
    cfg.algos["ntd"].options = {"no_such_argument": 1}
    with pytest.raises(ValueError, match=r"^algos\.ntd\.options\.no_such_argument: not an"):
        check_builds(cfg)


def _tiny_benchmark(frames: int, **kw) -> DeepGymConfig:
    """A2C and NTD on CartPole, one seed of ``frames`` frames, NTD's lr swept over two values
    on another seed for half the frames, 4 curve points."""
    return DeepGymConfig(
        envs={"cartpole": GymTaskConfig(frames=frames, seeds=[0], **CARTPOLE)},
        algos={
            "a2c": DeepAlgoConfig(algo="a2c", **SMALL["a2c"]),
            "ntd": DeepAlgoConfig(algo="ntd", **{**SMALL["ntd"], "lr_sweep": [1e-3, 3e-3]}),
        },
        sweep=SweepConfig(enabled=True, seeds=[100], frames_fraction=0.5),
        n_points=4,
        **kw,
    )


def test_run_writes_the_table_curves_and_logs(tmp_path):
    """A tiny benchmark end to end (2 algorithms × 1 seed × 128 frames, a 2-value sweep for
    NTD on another seed): the outputs exist and the table is consistent with the runs CSV."""
    import csv
    import json

    summary = run(_tiny_benchmark(128), tmp_path)
    for f in ("deep_gym.png", "deep_gym.csv", "deep_gym_runs.csv", "summary.json"):
        assert (tmp_path / f).stat().st_size > 0
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(summary))
    sweep = summary["sweep"]["cartpole"]["ntd"]
    assert sweep["frames"] == 64 and set(sweep["score"]) == {"0.001", "0.003"}
    assert sweep["chosen_lr"] == max((1e-3, 3e-3), key=lambda v: sweep["score"][f"{v:g}"])
    assert "a2c" not in summary["sweep"]["cartpole"]  # no lr_sweep: runs with its lr
    table = summary["table"]["cartpole"]
    assert table["ntd"]["lr"] == sweep["chosen_lr"] and table["a2c"]["lr"] == 1e-3
    with open(tmp_path / "deep_gym_runs.csv") as fh:
        runs = list(csv.DictReader(fh))
    assert [(r["algorithm"], int(r["frames"])) for r in runs] == [("a2c", 128), ("ntd", 128)]
    for r in runs:
        assert float(r["final_return"]) == pytest.approx(
            table[r["algorithm"]]["final_return_per_seed"][0], abs=0.01
        )
    with open(tmp_path / "deep_gym.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 2 * 4  # algorithms × grid points
    logs = list((tmp_path / "logs").rglob("*.csv"))
    assert any("episode_return" in p.name for p in logs)


def test_sweep_score_is_the_mean_of_the_late_curve():
    """Second half of the points, NaN (no episode yet) left out: an lr that peaks early and
    collapses scores below one that keeps improving."""
    nan = math.nan
    assert sweep_score(torch.tensor([nan, 10.0, 30.0, 50.0], dtype=torch.float64)) == 40.0
    assert sweep_score(torch.tensor([nan, nan, nan, 7.0], dtype=torch.float64)) == 7.0
    assert sweep_score(torch.tensor([nan, nan], dtype=torch.float64)) == -math.inf
    collapse = torch.tensor([20.0, 150.0, 10.0, 9.0], dtype=torch.float64)
    steady = torch.tensor([20.0, 40.0, 60.0, 80.0], dtype=torch.float64)
    assert collapse.mean() > steady.mean() - 25  # similar areas under the whole curve
    assert sweep_score(collapse) < sweep_score(steady)


def _numbers(summary: dict) -> dict:
    """The table's and sweep's numbers (wall and CPU times left out)."""
    drop = {"wall_s_per_run", "cpu_s_per_run", "frames_per_s"}
    table = {
        env: {a: {k: v for k, v in t.items() if k not in drop} for a, t in algos.items()}
        for env, algos in summary["table"].items()
    }
    sweep = {
        env: {a: {k: v for k, v in r.items() if k != "wall_s"} for a, r in algos.items()}
        for env, algos in summary["sweep"].items()
    }
    return {"table": table, "sweep": sweep}


def test_split_benchmark_jobs_share_one_run_cache(tmp_path, monkeypatch):
    """Two jobs (``only_algos``) given one ``cache_dir``, then a job with every algorithm: the
    last trains nothing (every run, sweep runs included, comes from the cache) and its table
    equals that of one uncached run; a changed setting is a new run."""
    import torchrl_nsg.experiments.deep_gym as dg

    def cfg(**kw):
        return _tiny_benchmark(96, plot=False, logger=DeepGymLoggerConfig(backend="none"), **kw)

    whole = run(cfg(cache_dir=None), tmp_path / "whole")
    cache = str(tmp_path / "cache")
    a = run(cfg(cache_dir=cache, only_algos=["a2c"]), tmp_path / "a")
    assert set(a["table"]["cartpole"]) == {"a2c"}
    run(cfg(cache_dir=cache, only_algos=["ntd"]), tmp_path / "b")
    assert len(list(Path(cache).glob("*.pt"))) == 1 + 2 + 1  # a2c; ntd's sweep (2 lrs), table

    def no_training(*args, **kwargs):
        raise AssertionError("a cached run was trained again")

    monkeypatch.setattr(dg, "train_one", no_training)
    both = run(cfg(cache_dir=cache), tmp_path / "c")
    assert _numbers(both) == _numbers(whole)
    with pytest.raises(AssertionError, match="trained again"):
        changed = cfg(cache_dir=cache, only_algos=["a2c"])
        changed.algos["a2c"].entropy_coeff = 0.02
        run(changed, tmp_path / "d")


def test_bad_run_selection_is_refused():
    base = {"envs": {"c": GymTaskConfig()}, "algos": {"ppo": DeepAlgoConfig()}}
    with pytest.raises(ValueError, match="only_algos"):
        DeepGymConfig(**base, only_algos=["sac"])
    with pytest.raises(ValueError, match="only_envs"):
        DeepGymConfig(**base, only_envs=["acrobot"])
    with pytest.raises(ValueError, match="cache_dir"):
        DeepGymConfig(**base, cache_dir="")
