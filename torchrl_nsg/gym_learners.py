"""One deep-policy learner on a gymnasium task: the thesis's estimators on an MLP actor, or
TorchRL's A2C and PPO, trained through a ``torchrl.collectors.Collector``.

:func:`train_one` builds one learner (:func:`build`: the env, the networks, the loss, its optimizer
and the update of one batch) from a task (:class:`GymTaskConfig`: a gymnasium id, a frame
budget, the observation and reward scales) and an algorithm (:class:`DeepAlgoConfig`: an entry of
:data:`ALGORITHMS` and its settings), and runs it through
:func:`~torchrl_nsg.training.train_online` for a frame budget; it returns the finished training
episodes (:class:`RunResult`). The benchmark of ``experiments/deep_gym.py`` runs it on every
(env, algorithm, seed) of its config.

**Algorithms** (:data:`ALGORITHMS`): ``a2c`` and ``ppo`` (``torchrl.objectives.A2CLoss`` /
``ClipPPOLoss`` with ``GAE``, Adam, TorchRL's and CleanRL's layout), ``ntd`` and
``extended_ntd`` (:class:`~torchrl_nsg.objectives.NTDLoss`,
:class:`~torchrl_nsg.objectives.ExtendedNTDLoss`, thesis ch. 3.2-3.3: the discounted natural
gradient with a linear TD(λ_v) critic on random Fourier features), ``lslsd_pg`` and ``nsg``
(:class:`~torchrl_nsg.objectives.LSLSDPGLoss` with b*, ch. 4.3, and
:class:`~torchrl_nsg.objectives.NSGLoss`, ch. 5.4: the γ-free estimators on an LSD critic, the
episodic task read as one continuing chain by
:class:`~torchrl_nsg.objectives.ContinuingChainLoss`). The estimators reach the actor through
:class:`~torchrl_nsg.modules.ActorScorePolicy` and its ``loss_actor`` (docs/design.md, *Loss
convention*). A further estimator is one row of :data:`ALGORITHMS` (:func:`streaming_estimator`,
:func:`gamma_free_estimator`).

**Shapes.** One env: the Collector's batch is ``[T]`` (T = ``frames_per_batch``), an observation
``[n_obs]``; ``num_envs = N > 1`` envs (gymnasium's ``SyncVectorEnv``): ``[N, T / N]``, read
by the streaming estimators as N chains of one learner. The actor (2×64 tanh MLP, d parameters:
4610 on CartPole) and the value network are the same for every algorithm at a given seed. A run's
result: ``episode_frames [E]``, ``episode_returns [E]`` (E finished episodes) and
``final_actor [d]``.

The readings (networks, episodes and resets, the reset transition of the γ-free pair,
vectorised chains) are in docs/design.md, *The deep-policy benchmark*.

Examples:
    >>> from torchrl_nsg.gym_learners import DeepAlgoConfig, GymTaskConfig, train_one
    >>> task = GymTaskConfig("CartPole-v1", frames=256, obs_scale=[2.4, 3.0, 0.21, 3.5])
    >>> acfg = DeepAlgoConfig(algo="ntd", lr=3e-3, frames_per_batch=32, critic_features=32)
    >>> res = train_one(task, acfg, seed=0, lr=acfg.lr)  # 8 actor steps along ŵ
    >>> res.frames, res.diverged, res.final_actor.shape
    (256, False, torch.Size([4610]))
    >>> res.episode_returns.shape == res.episode_frames.shape  # [E]: every finished episode
    True
    >>> bool((res.episode_returns >= 5).all())  # the pole cannot fall faster
    True
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from torchrl_nsg._validation import (
    check_choice,
    check_in_range,
    check_int,
    check_list,
    check_positive,
    check_positive_or_none,
)
from torchrl_nsg.modules.random_features import RandomFourierFeatures
from torchrl_nsg.objectives.continuing_chain import ContinuingChainLoss
from torchrl_nsg.objectives.registry import build_loss, loss_schema
from torchrl_nsg.training import train_online

__all__ = [
    "ALGORITHMS",
    "LOGGED",
    "Algorithm",
    "DeepAlgoConfig",
    "GymTaskConfig",
    "RunResult",
    "build",
    "env_specs",
    "gamma_free_estimator",
    "make_env",
    "make_networks",
    "streaming_estimator",
    "train_one",
]


# ----- config ------------------------------------------------------------------------------------
def _check_finite(name: str, value: float) -> float:
    return check_in_range(
        name, value, -math.inf, math.inf, low_inclusive=False, high_inclusive=False
    )


@dataclass
class GymTaskConfig:
    """One gymnasium task: its id, frame budget, observation and reward scales, and the seeds
    and return threshold of the benchmark's table (``experiments/deep_gym.py``)."""

    #: gymnasium id (``CartPole-v1``, ``Acrobot-v1``, ``Pendulum-v1``, or another classic task).
    env_id: str = "CartPole-v1"
    #: env frames per run, the same for every algorithm.
    frames: int = 100_000
    #: seeds of the table's runs (the sweep uses ``sweep.seeds``).
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    #: return the table's "frames to threshold" refers to.
    threshold: float = 475.0
    #: per-component scale of the observation for the estimators' random-feature critic
    #: (empty: 1 for every component).
    obs_scale: list[float] = field(default_factory=list)
    #: the learners see reward × reward_scale (returns are reported unscaled).
    reward_scale: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"env_id: expected a gymnasium id, got {self.env_id!r}")
        check_int("frames", self.frames, 1)
        check_list("seeds", self.seeds, distinct=True, item=lambda n, v: check_int(n, v, 0))
        _check_finite("threshold", self.threshold)
        if self.obs_scale:
            check_list("obs_scale", self.obs_scale, item=check_positive)
        check_positive("reward_scale", self.reward_scale)


@dataclass
class DeepAlgoConfig:
    """One algorithm: its entry in :data:`ALGORITHMS`, step size(s), batch and loss settings.

    Fields under "TorchRL losses" are read by ``a2c``/``ppo``, those under "streaming
    estimators" by the NTD family; ``options`` passes further keyword arguments to the
    estimator's loss (for estimators added later; the benchmark checks them by building every
    learner before any run starts)."""

    #: key of :data:`ALGORITHMS`.
    algo: str = "ppo"
    #: legend (default: the algorithm's).
    label: str = ""
    #: step size: Adam's (a2c, ppo) or α_θ of θ := θ + α_θ·direction (SGD; NTD family).
    lr: float = 2.5e-4
    #: learning rates tried by the sweep (empty: only ``lr``).
    lr_sweep: list[float] = field(default_factory=list)
    #: frames per collected batch, over all envs (``num_envs`` × T of the slice).
    frames_per_batch: int = 512
    #: envs stepped side by side (gymnasium's ``SyncVectorEnv`` when > 1): the batch is
    #: ``[num_envs, frames_per_batch // num_envs]``; the streaming estimators keep one trace per
    #: env (chain) and average their increments over the chains (docs/design.md, *The
    #: deep-policy benchmark*, *Vectorised envs*).
    num_envs: int = 1
    #: discount γ of GAE and of the NTD family.
    gamma: float = 0.99
    # -- TorchRL losses
    #: GAE's λ.
    gae_lambda: float = 0.95
    #: passes over each batch (PPO; 1 for A2C).
    epochs: int = 1
    #: minibatches per pass.
    minibatches: int = 1
    #: PPO's clip ε.
    clip_epsilon: float = 0.2
    #: entropy bonus coefficient.
    entropy_coeff: float = 0.01
    #: value-loss coefficient.
    critic_coeff: float = 0.5
    #: value loss: ``l2``, ``l1`` or ``smooth_l1``.
    loss_critic_type: str = "l2"
    #: normalise the advantages of each minibatch.
    normalize_advantage: bool = False
    #: gradient-norm clip (0: none).
    max_grad_norm: float = 0.5
    #: Adam's ε.
    adam_eps: float = 1e-5
    # -- streaming estimators (NTD family)
    #: λ_w of the score trace.
    lam_w: float = 0.0
    #: forgetting β of ŵ.
    beta: float = 1.0
    #: α_w (α̃_w with ``normalize_step``).
    alpha_w: float = 0.05
    #: α_w = α̃_w / E‖ψ‖ (ch. 3.2.5).
    normalize_step: bool = True
    #: forgetting ρ of E‖ψ‖.
    norm_forgetting: float = 0.9999
    #: α_b of extended NTD's B̂.
    alpha_b: float = 0.01
    #: λ_b of extended NTD's B̂.
    lam_b: float = 0.0
    #: TD(λ_v) critic: α_v and λ_v.
    alpha_v: float = 0.1
    lam_v: float = 0.0
    #: number D of random Fourier features of the critic (0: the raw observation).
    critic_features: int = 256
    #: bandwidth σ of the random features (in units of the scaled observation).
    critic_bandwidth: float = 1.0
    #: optimizer applying the direction: ``sgd`` (θ += lr·direction) or ``adam``.
    optimizer: str = "sgd"
    #: anneal the step size linearly from ``lr`` to 0 over the run's frames (CleanRL's PPO
    #: default), set before each update from the frames collected so far; every algorithm.
    anneal_lr: bool = False
    # -- γ-free estimators (LSLSD-PG, model-free NSG)
    #: number of random Fourier features of the LSD critic's basis φ(s) (0: the raw
    #: observation); e = this + 1.
    lsd_features: int = 32
    #: bandwidth of the LSD basis (in units of the scaled observation).
    lsd_bandwidth: float = 1.0
    #: reward of the reset transition s_terminal → s_0 of the continuing chain (docs/design.md,
    #: *The deep-policy benchmark*, *Episodes and resets*).
    reset_reward: float = 0.0
    # -- stability options beyond the thesis (docs/design.md, *Stability options*)
    #: bound on the per-step gain of the LMS recursions (the NTD pair's ŵ, B̂ and TD critic,
    #: model-free NSG's w); null: the recursions as printed. Refused for a2c, ppo, lslsd_pg.
    max_gain: float | None = None
    #: bound c on the Fisher length of the actor's direction (every thesis estimator); null: off.
    max_fisher_norm: float | None = None
    #: further keyword arguments of the estimator's loss.
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_choice("algo", self.algo, ALGORITHMS)
        check_positive("lr", self.lr)
        if self.lr_sweep:
            check_list("lr_sweep", self.lr_sweep, distinct=True, item=check_positive)
        check_int("frames_per_batch", self.frames_per_batch, 1)
        check_int("num_envs", self.num_envs, 1)
        if self.frames_per_batch % self.num_envs:
            raise ValueError(
                f"num_envs: must divide frames_per_batch ({self.frames_per_batch}), "
                f"got {self.num_envs}"
            )
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_in_range("gae_lambda", self.gae_lambda, 0.0, 1.0)
        check_int("epochs", self.epochs, 1)
        check_int("minibatches", self.minibatches, 1)
        if self.frames_per_batch % self.minibatches:
            raise ValueError(
                f"minibatches: must divide frames_per_batch ({self.frames_per_batch}), "
                f"got {self.minibatches}"
            )
        check_in_range("clip_epsilon", self.clip_epsilon, 0.0, 1.0, low_inclusive=False)
        check_positive("entropy_coeff", self.entropy_coeff, allow_zero=True)
        check_positive("critic_coeff", self.critic_coeff)
        check_choice("loss_critic_type", self.loss_critic_type, ("l2", "l1", "smooth_l1"))
        check_positive("max_grad_norm", self.max_grad_norm, allow_zero=True)
        check_positive("adam_eps", self.adam_eps)
        check_in_range("lam_w", self.lam_w, 0.0, 1.0)
        check_in_range("beta", self.beta, 0.0, 1.0)
        check_positive("alpha_w", self.alpha_w)
        check_in_range("norm_forgetting", self.norm_forgetting, 0.0, 1.0, low_inclusive=False)
        check_positive("alpha_b", self.alpha_b, allow_zero=True)
        check_in_range("lam_b", self.lam_b, 0.0, 1.0)
        check_positive("alpha_v", self.alpha_v)
        check_in_range("lam_v", self.lam_v, 0.0, 1.0)
        check_int("critic_features", self.critic_features, 0)
        check_positive("critic_bandwidth", self.critic_bandwidth)
        check_choice("optimizer", self.optimizer, ("sgd", "adam"))
        if not isinstance(self.anneal_lr, bool):
            raise ValueError(f"anneal_lr: expected a bool, got {self.anneal_lr!r}")
        check_int("lsd_features", self.lsd_features, 0)
        check_positive("lsd_bandwidth", self.lsd_bandwidth)
        for name in ("max_gain", "max_fisher_norm"):
            check_positive_or_none(name, getattr(self, name))
        algorithm = ALGORITHMS[self.algo]
        if self.max_gain is not None and not algorithm.bounds_gain:
            raise ValueError(
                f"max_gain: {self.algo} has no LMS recursion to bound (got {self.max_gain})"
            )
        _check_finite("reset_reward", self.reset_reward)
        if not isinstance(self.options, dict):
            raise ValueError(f"options: expected a mapping, got {type(self.options).__name__}")

    @property
    def lrs(self) -> list[float]:
        """The sweep's candidates (``[lr]`` without a sweep list)."""
        return list(self.lr_sweep) or [self.lr]


# ----- components --------------------------------------------------------------------------------
def make_env(task: GymTaskConfig, seed: int, num_envs: int = 1, *, vectorized: bool | None = None):
    """``GymEnv(task.env_id)`` (categorical actions as indices) with ``RewardSum`` (the raw
    episode return, ``episode_reward``) and, when ``reward_scale != 1``, ``RewardScaling``
    after it; seeded with ``seed``.

    With ``num_envs > 1`` (or ``vectorized=True``) the base env is gymnasium's
    ``SyncVectorEnv`` of ``num_envs`` copies (batch ``[num_envs]``, env ``i`` seeded
    ``seed + i``) with autoreset off, wrapped by ``GymWrapper``: TorchRL then resets the envs
    whose episode ended, as for one env, so every env's episodes are those it would run alone."""
    import gymnasium as gym
    from torchrl.envs import GymEnv, GymWrapper, RewardScaling, RewardSum, TransformedEnv

    if vectorized is None:
        vectorized = num_envs > 1
    if vectorized:
        vec = gym.vector.SyncVectorEnv(
            [lambda: gym.make(task.env_id)] * num_envs,
            autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        )
        base = GymWrapper(vec, categorical_action_encoding=True)
    else:
        base = GymEnv(task.env_id, categorical_action_encoding=True)
    env = TransformedEnv(base, RewardSum(reset_keys=["_reset"]))
    if task.reward_scale != 1.0:
        env.append_transform(RewardScaling(loc=0.0, scale=task.reward_scale))
    env.set_seed(seed)
    return env


def env_specs(env):
    """``(observation_spec, action_spec)`` of one of ``env``'s envs (batch dims removed)."""
    obs, act = env.observation_spec, env.action_spec
    for _ in env.batch_size:
        obs, act = obs[0], act[0]
    return obs, act


def make_networks(env) -> tuple[nn.Module, nn.Module]:
    """``(actor, value)``: the shared 2×64 tanh MLP actor (``ProbabilisticActor``,
    ``Categorical`` or ``TanhNormal`` from the env's action spec, ``return_log_prob``) and the
    value network (``ValueOperator``, same body, one output). Seed torch's RNG first."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.data import Categorical as CategoricalSpec
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

    obs_spec, spec = env_specs(env)
    n_obs = obs_spec["observation"].shape[-1]
    body = {"num_cells": [64, 64], "activation_class": nn.Tanh}
    if isinstance(spec, CategoricalSpec):
        n_act = int(spec.space.n)
        net = MLP(in_features=n_obs, out_features=n_act, **body)
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["logits"])
        actor = ProbabilisticActor(
            module,
            in_keys=["logits"],
            spec=spec,
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
    else:
        n_act = spec.shape[-1]
        net = nn.Sequential(
            MLP(in_features=n_obs, out_features=2 * n_act, **body), NormalParamExtractor()
        )
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        actor = ProbabilisticActor(
            module,
            in_keys=["loc", "scale"],
            spec=spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
            return_log_prob=True,
        )
    value = ValueOperator(MLP(in_features=n_obs, out_features=1, **body), in_keys=["observation"])
    return actor, value


# ----- learners ----------------------------------------------------------------------------------
def _adam(params, acfg: DeepAlgoConfig, lr: float) -> torch.optim.Optimizer:
    return torch.optim.Adam(params, lr=lr, eps=acfg.adam_eps)


def _actor_optimizer(policy, acfg: DeepAlgoConfig, lr: float) -> torch.optim.Optimizer:
    """SGD (θ := θ + lr·direction through ``loss_actor``) or Adam on the actor's parameters."""
    params = list(policy.parameters())
    if acfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr)
    return _adam(params, acfg, lr)


def _feature_map(env, task: GymTaskConfig, acfg: DeepAlgoConfig, seed: int):
    n_obs = env.observation_spec["observation"].shape[-1]
    gen = torch.Generator().manual_seed(10_007 * seed + 1)
    return RandomFourierFeatures(
        n_obs,
        acfg.critic_features,
        bandwidth=acfg.critic_bandwidth,
        scale=task.obs_scale or None,
        generator=gen,
    )


def streaming_estimator(label: str, name: str, fields: tuple[str, ...] = ()) -> Algorithm:
    """The :class:`Algorithm` (legend ``label``) of a streaming estimator: ``name`` = its name in
    :data:`torchrl_nsg.objectives.registry.LOSSES` of a
    :class:`~torchrl_nsg.objectives.common.StreamingLoss` taking ``(policy, value_critic,
    **kwargs)``, built on ``ActorScorePolicy(actor)`` with the TD(λ_v)
    random-feature critic, the NTD-family settings (γ, λ_w, β, α_w, step normalisation), the
    config fields ``fields`` (e.g. extended NTD's ``alpha_b``, ``lam_b``) and ``options``."""

    def make(actor, value, env, task: GymTaskConfig, acfg: DeepAlgoConfig, seed: int, lr: float):
        from torchrl_nsg.modules import ActorScorePolicy, TDLambdaValueCritic

        policy = ActorScorePolicy(actor, observation_spec=env_specs(env)[0])
        phi = _feature_map(env, task, acfg, seed)
        critic = TDLambdaValueCritic(
            phi.n_out,
            alpha_v=acfg.alpha_v,
            gamma=acfg.gamma,
            lam=acfg.lam_v,
            feature_map=phi,
            dtype=torch.float32,
            max_gain=acfg.max_gain,
        )
        kwargs = {
            "gamma": acfg.gamma,
            "lam_w": acfg.lam_w,
            "beta": acfg.beta,
            "alpha_w": acfg.alpha_w,
            "normalize_step": acfg.normalize_step,
            "norm_forgetting": acfg.norm_forgetting,
            "max_gain": acfg.max_gain,
            "max_fisher_norm": acfg.max_fisher_norm,
        }
        kwargs.update({f: getattr(acfg, f) for f in fields})
        kwargs.update(acfg.options)
        loss = build_loss(name, policy, critic, **kwargs)
        return loss, _actor_optimizer(policy, acfg, lr), {}

    return Algorithm(label, make, loss=name)


def gamma_free_estimator(label: str, name: str, defaults: dict[str, Any]) -> Algorithm:
    """The :class:`Algorithm` (legend ``label``) of a γ-free estimator's learner
    (:class:`~torchrl_nsg.objectives.ContinuingChainLoss`): ``name`` = the
    registry name of an LSD-based loss taking ``(actor_network, *, lsd_feature_map,
    **kwargs)`` (LSLSD-PG, NSG), built on ``ActorScorePolicy(actor)`` with the LSD basis φ(s)
    = random Fourier features of the scaled observation (``lsd_features``, ``lsd_bandwidth``;
    drawn from the run's seed, apart from the value critic's) and ``defaults`` updated by the
    config's ``options``; on a vectorised env of N copies the loss has ``chain_shape = (N,)``. No
    value critic and no γ: the estimators are those of the average reward of the continuing
    chain."""

    def make(actor, value, env, task: GymTaskConfig, acfg: DeepAlgoConfig, seed: int, lr: float):
        from torchrl_nsg.modules import ActorScorePolicy

        policy = ActorScorePolicy(actor, observation_spec=env_specs(env)[0])
        n_obs = env.observation_spec["observation"].shape[-1]
        phi = RandomFourierFeatures(
            n_obs,
            acfg.lsd_features,
            bandwidth=acfg.lsd_bandwidth,
            scale=task.obs_scale or None,
            generator=torch.Generator().manual_seed(10_007 * seed + 2),
        )
        options = {"max_fisher_norm": acfg.max_fisher_norm, **defaults, **acfg.options}
        if acfg.max_gain is not None:  # NSG's inversion-free w recursion (LSLSD-PG: refused)
            options["max_gain"] = acfg.max_gain
        if env.batch_size:  # vectorised: one LSD critic and one set of statistics per env
            options["chain_shape"] = tuple(env.batch_size)
        loss = build_loss(name, policy, lsd_feature_map=phi, **options)
        chain = ContinuingChainLoss(loss, policy, acfg.reset_reward)
        return chain, _actor_optimizer(policy, acfg, lr), {}

    return Algorithm(label, make, loss=name)


def _torchrl_update(actor, value, acfg: DeepAlgoConfig, lr: float) -> tuple:
    """Adam on the actor's and the value network's parameters, and the update of one batch:
    GAE (γ, λ_GAE) recomputed every epoch, ``epochs × minibatches`` steps, gradient-norm
    clipping (TorchRL's sota-implementations / CleanRL layout)."""
    from torchrl.objectives.value import GAE

    opt = _adam(list(actor.parameters()) + list(value.parameters()), acfg, lr)
    update = {
        "epochs": acfg.epochs,
        "minibatches": acfg.minibatches,
        "advantage": GAE(gamma=acfg.gamma, lmbda=acfg.gae_lambda, value_network=value),
        "max_grad_norm": acfg.max_grad_norm if acfg.max_grad_norm > 0 else None,
    }
    return opt, update


def _make_a2c(actor, value, env, task, acfg: DeepAlgoConfig, seed: int, lr: float):
    from torchrl.objectives import A2CLoss

    loss = A2CLoss(
        actor,
        value,
        entropy_bonus=acfg.entropy_coeff > 0,
        entropy_coeff=acfg.entropy_coeff,
        critic_coeff=acfg.critic_coeff,
        loss_critic_type=acfg.loss_critic_type,
        **acfg.options,
    )
    return (loss, *_torchrl_update(actor, value, acfg, lr))


def _make_ppo(actor, value, env, task, acfg: DeepAlgoConfig, seed: int, lr: float):
    from torchrl.objectives import ClipPPOLoss

    loss = ClipPPOLoss(
        actor,
        value,
        clip_epsilon=acfg.clip_epsilon,
        entropy_bonus=acfg.entropy_coeff > 0,
        entropy_coeff=acfg.entropy_coeff,
        critic_coeff=acfg.critic_coeff,
        loss_critic_type=acfg.loss_critic_type,
        normalize_advantage=acfg.normalize_advantage,
        **acfg.options,
    )
    return (loss, *_torchrl_update(actor, value, acfg, lr))


@dataclass(frozen=True)
class Algorithm:
    """An entry of the algorithm table: a legend and ``make(actor, value, env, task, acfg,
    seed, lr) -> (loss, optimizer, update)``: the loss module, its optimizer and the keywords
    of :func:`~torchrl_nsg.training.train_online` for one batch's update."""

    label: str
    make: Callable[..., Any]
    #: the registry name of the thesis loss it builds (``None``: a TorchRL loss).
    loss: str | None = None

    @property
    def bounds_gain(self) -> bool:
        """Whether its loss has an LMS recursion that ``max_gain`` bounds (the loss takes it)."""
        if self.loss is None:
            return False
        return any(f.name == "max_gain" for f in dataclasses.fields(loss_schema(self.loss)))


#: The algorithm table. A further estimator of the package is one row here —
#: ``streaming_estimator(label, "<registry name>", fields)`` when its loss takes a value critic
#: like NTD's, ``gamma_free_estimator(label, "<registry name>", defaults)`` when it is an LSD-based
#: average-reward loss — and one ``conf/deep_gym/algo/<name>.yaml`` (its settings in ``options``).
ALGORITHMS: dict[str, Algorithm] = {
    "a2c": Algorithm("A2C (TorchRL A2CLoss, GAE)", _make_a2c),
    "ppo": Algorithm("PPO (TorchRL ClipPPOLoss, GAE)", _make_ppo),
    "ntd": streaming_estimator("NTD (NTDLoss, ActorScorePolicy)", "ntd"),
    "extended_ntd": streaming_estimator(
        "extended NTD (ExtendedNTDLoss)", "extended_ntd", ("alpha_b", "lam_b")
    ),
    "lslsd_pg": gamma_free_estimator(
        "LSLSD-PG:b* (LSLSDPGLoss, γ-free)", "lslsd_pg", {"baseline": "b_star"}
    ),
    "nsg": gamma_free_estimator(
        "model-free NSG (NSGLoss, γ-free)",
        "nsg",
        {"estimator": "gradient", "normalize_step": True},
    ),
}


# ----- one run -----------------------------------------------------------------------------------
@dataclass
class RunResult:
    """Episode ends ``episode_frames [E]`` (env frames at the end of each finished training
    episode), their returns ``episode_returns [E]``, the frames run, the wall time and the CPU
    time of this process (on a shared machine the wall time depends on the load, the CPU time
    much less)."""

    episode_frames: torch.Tensor
    episode_returns: torch.Tensor
    frames: int
    wall_s: float
    cpu_s: float = math.nan
    diverged: bool = False
    #: the actor's parameters at the end, flattened in ``named_parameters`` order.
    final_actor: torch.Tensor | None = None


def build(
    task: GymTaskConfig,
    acfg: DeepAlgoConfig,
    seed: int,
    lr: float,
    *,
    vectorized: bool | None = None,
):
    """``(env, actor, loss, optimizer, update)`` of one run, seeded with ``seed`` (the same env
    seed and initial networks for every algorithm); ``acfg.num_envs`` envs (``vectorized``: see
    :func:`make_env`); ``update`` holds :func:`~torchrl_nsg.training.train_online`'s keywords
    of one batch's update (epochs, minibatches, advantage, gradient clipping)."""
    env = make_env(task, seed, acfg.num_envs, vectorized=vectorized)
    torch.manual_seed(seed)
    actor, value = make_networks(env)
    loss, opt, update = ALGORITHMS[acfg.algo].make(actor, value, env, task, acfg, seed, lr)
    return env, actor, loss, opt, update


#: the outputs a run logs, where its loss has them (``lr`` is the optimizer's).
LOGGED = (
    "loss_objective", "loss_critic", "loss_entropy", "npg_norm", "td_error", "step_size",
    "baseline_criterion", "gain_peak", "capped_share", "fisher_norm", "direction_norm",
    "reset_transitions", "diverged",
)  # fmt: skip


def train_one(
    task: GymTaskConfig,
    acfg: DeepAlgoConfig,
    seed: int,
    lr: float,
    *,
    frames: int | None = None,
    logger=None,
    tag: str = "",
    log_every: int = 1,
    progress: bool = False,
    vectorized: bool | None = None,
) -> RunResult:
    """Train one learner for ``frames`` (default ``task.frames``, rounded up to whole batches)
    env frames: a ``Collector`` into :func:`~torchrl_nsg.training.train_online` (episodes
    counted, the run stopped at a non-finite parameter); returns the finished training
    episodes. ``anneal_lr``: ``LambdaLR`` with lr·(1 − k/K) at the k-th of K updates."""
    from torchrl.collectors import Collector

    t0, c0 = time.perf_counter(), time.process_time()
    env, actor, loss, opt, update = build(task, acfg, seed, lr, vectorized=vectorized)
    T = acfg.frames_per_batch
    steps = math.ceil((frames or task.frames) / T)
    scheduler = None
    if acfg.anneal_lr:
        scheduler = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 - k / steps)
    record = [k for k in LOGGED if k in loss.out_keys] + ["lr"]
    torch.manual_seed(seed)
    collector = Collector(
        env,
        actor,
        frames_per_batch=T,
        total_frames=steps * T,
        auto_register_policy_transforms=False,  # the MLP actor needs no recurrent transform
    )
    try:
        out = train_online(
            loss,
            opt,
            steps=steps,
            data=collector,
            record=record,
            **update,
            scheduler=scheduler,
            episodes=True,
            stop_nonfinite=True,
            logger=logger,
            log_every=log_every,
            log_prefix=f"{tag}/",
            progress=progress,
            desc=tag,
        )
    finally:
        collector.shutdown()
    diverged = "stopped_at" in out or ("diverged" in out and bool(out["diverged"].any()))
    return RunResult(
        out["episode_frames"],
        out["episode_returns"],
        int(out["frames"]),
        time.perf_counter() - t0,
        time.process_time() - c0,
        diverged,
        torch.cat([p.detach().flatten() for p in actor.parameters()]),
    )
