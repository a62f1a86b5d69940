"""Structured (dataclass) configs of the Hydra experiments, stored in Hydra's ConfigStore.

Hydra merges ``conf/*.yaml`` and command-line overrides into these schemas in struct mode, so an
unknown key fails at composition. :func:`to_config` then builds the dataclasses, whose
``__post_init__`` checks every range and names the offending field — all before any work starts.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from torchrl_nsg._validation import (
    check_in_range,
    check_int,
    check_positive,
    check_positive_or_none,
)

__all__ = [
    "LOGGER_BACKENDS",
    "AlgoConfig",
    "EnvConfig",
    "LoggerConfig",
    "StabilityConfig",
    "TrainConfig",
    "check_keys",
    "env_names",
    "log_summary",
    "make_logger",
    "register_configs",
    "to_config",
    "to_dataclass",
    "with_logger",
]

METRIC_NAMES = ("identity", "kakade", "nsg", "newton")
STEP_RULE_NAMES = ("fixed", "metric_length")
#: logger backend (``torchrl.record.loggers.get_logger``) -> the package it needs beyond torchrl.
LOGGER_BACKENDS: dict[str, str | None] = {
    "csv": None,
    "tensorboard": "tensorboard",
    "wandb": "wandb",
    "mlflow": "mlflow",
    "none": None,
}
LOGGER_NAMES = tuple(LOGGER_BACKENDS)


def env_names() -> tuple[str, ...]:
    """The MDP names :func:`~torchrl_nsg.envs.generators.make_mdp` builds, read from the
    generators module itself (every function it exports that returns a ``FiniteMDP``, but
    ``make_mdp``), so that a new generator is a valid ``env.name`` without an edit here.

    Examples:
        >>> from torchrl_nsg.config import env_names
        >>> "kakade_two_state" in env_names() and "random_mdp" in env_names()
        True
    """
    from torchrl_nsg.envs import generators  # lazy: the envs package imports torchrl

    return tuple(
        name
        for name in generators.__all__
        if name != "make_mdp"
        and inspect.isfunction(fn := getattr(generators, name))
        and fn.__annotations__.get("return") in ("FiniteMDP", generators.FiniteMDP)
    )


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}: must be one of {list(choices)}, got {value!r}")


@dataclass
class StabilityConfig:
    """The stability options beyond the thesis (docs/design.md, *Stability options*; ``None``,
    the default, is the thesis's algorithm), the base of the figure configs that offer them:
    ``max_gain`` bounds the per-step gain of the LMS-type recursions, ``max_fisher_norm`` the
    Fisher length of the actor's direction."""

    max_gain: float | None = None
    max_fisher_norm: float | None = None

    def __post_init__(self) -> None:
        for name in ("max_gain", "max_fisher_norm"):
            check_positive_or_none(name, getattr(self, name))


@dataclass
class EnvConfig:
    """A finite MDP task and its population.

    ``population`` independent learners; for random generators each learner gets its own MDP draw
    (and θ0), for fixed MDPs the learners are copies (useful only with a perturbed ``theta0_std``).
    """

    name: str = "kakade_two_state"
    n_states: int = 10
    population: int = 1
    seed: int = 0
    steps: int = 1000
    #: std of a Gaussian perturbation added to the generator's θ0 (0: the thesis's θ0).
    theta0_std: float = 0.0
    #: success: normalized final reward (R − min R)/(max R − min R) above this (thesis: 0.95).
    success_threshold: float = 0.95

    def __post_init__(self) -> None:
        _check_choice("env.name", self.name, env_names())
        check_int("env.n_states", self.n_states, 2)
        check_int("env.population", self.population, 1)
        check_int("env.steps", self.steps, 1)
        check_int("env.seed", self.seed, 0)
        check_in_range("env.theta0_std", self.theta0_std, 0.0, float("inf"), high_inclusive=False)
        check_in_range("env.success_threshold", self.success_threshold, 0.0, 1.0)


@dataclass
class AlgoConfig:
    """An exact-metric learner θ := θ + α·G⁺∇R (see ``ExactMetricLoss``)."""

    metric: str = "nsg"
    lr: float = 0.1
    step_rule: str = "fixed"
    logit_bound: float = 50.0
    label: str = ""

    def __post_init__(self) -> None:
        _check_choice("algo.metric", self.metric, METRIC_NAMES)
        _check_choice("algo.step_rule", self.step_rule, STEP_RULE_NAMES)
        check_positive("algo.lr", self.lr)
        check_in_range("algo.logit_bound", self.logit_bound, 1.0, 700.0)


@dataclass
class LoggerConfig:
    """Scalars through ``torchrl.record.loggers.get_logger`` under ``<run dir>/logs`` (every
    entry point: the main job and deep-gym log their curves, the figures their summary).
    ``tensorboard``, ``wandb`` and ``mlflow`` need their package (the ``loggers`` extra);
    ``none`` disables logging. The backend is checked before any work."""

    backend: str = "csv"
    #: log every this many updates (the main job) or collected batches (deep-gym).
    log_every: int = 10
    #: wandb without a network (``WandbLogger(offline=True)``).
    offline: bool = True

    def __post_init__(self) -> None:
        _check_choice("logger.backend", self.backend, LOGGER_NAMES)
        pkg = LOGGER_BACKENDS[self.backend]
        if pkg is not None and importlib.util.find_spec(pkg) is None:
            raise ValueError(
                f"logger.backend: {self.backend!r} needs the {pkg!r} package, which is not "
                f"installed (pip install {pkg}), or choose 'csv' or 'none'"
            )
        check_int("logger.log_every", self.log_every, 1)


def make_logger(cfg: LoggerConfig, out_dir: str | os.PathLike, exp_name: str):
    """The run's ``torchrl.record.loggers`` logger for a :class:`LoggerConfig`
    (``get_logger(backend, <out_dir>/logs, exp_name)``; wandb offline unless configured), or
    ``None`` for ``backend="none"``."""
    if cfg.backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs: dict[str, Any] = {}
    if cfg.backend == "wandb":
        kwargs["wandb_kwargs"] = {"offline": cfg.offline, "project": "torchrl_nsg"}
    return get_logger(cfg.backend, str(Path(out_dir) / "logs"), exp_name, **kwargs)


def log_summary(logger: Any, summary: Any, prefix: str = "summary") -> int:
    """Log every finite number of a (nested) summary as a scalar at step 0, under its path
    joined by ``/`` (``summary/random10/nsg/success_rate``); returns how many were logged."""
    n = 0

    def walk(node: Any, path: str) -> None:
        nonlocal n
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{path}/{k}")
        elif isinstance(node, (int, float)) and not isinstance(node, bool):
            if math.isfinite(node):
                logger.log_scalar(path, float(node), step=0)
                n += 1

    walk(summary, prefix)
    return n


@dataclass
class TrainConfig:
    """Top-level config of ``trainers/train.py``: every algo runs on every env."""

    envs: dict[str, EnvConfig] = field(default_factory=dict)
    algos: dict[str, AlgoConfig] = field(default_factory=dict)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    record_every: int = 1
    progress: bool = True
    plot: bool = True
    #: torch intra-op threads (0: leave torch's default). One thread is fastest for the small
    #: per-learner tensors of finite MDPs; raise it for populations of large MDPs.
    threads: int = 1
    #: checkpoint every this many steps of a pair (0: only when the pair ends); a rerun in the
    #: same run directory resumes from the checkpoints (``resume=false``: start afresh).
    checkpoint_every: int = 0
    resume: bool = True
    #: step-size sweep (``trainers/train.py sweep_lrs=[...]``): instead of the comparison, every
    #: algo runs with every α of the grid on the randomly generated envs drawn with
    #: ``seed + sweep_seed_offset`` (held out from the comparison's MDPs); the table and the
    #: choice per algo (largest success rate, then fewest median steps to success) are printed.
    sweep_lrs: list[float] = field(default_factory=list)
    sweep_seed_offset: int = 1000

    def __post_init__(self) -> None:
        if not self.envs:
            raise ValueError("envs: at least one env is needed")
        if not self.algos:
            raise ValueError("algos: at least one algo is needed")
        check_int("record_every", self.record_every, 1)
        check_int("threads", self.threads, 0)
        check_int("checkpoint_every", self.checkpoint_every, 0)
        check_int("sweep_seed_offset", self.sweep_seed_offset, 1)
        for i, v in enumerate(self.sweep_lrs):
            check_positive(f"sweep_lrs[{i}]", v)


def register_configs() -> None:
    """Store the schemas in Hydra's ConfigStore (``base_train``, ``env/base``, ``algo/base``)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="base_train", node=TrainConfig)
    cs.store(group="env", name="base_env", node=EnvConfig)
    cs.store(group="algo", name="base_algo", node=AlgoConfig)
    cs.store(group="logger", name="base_logger", node=LoggerConfig)


def check_keys(node: DictConfig, schema: type, path: str = "") -> None:
    """Refuse keys that the dataclass ``schema`` does not have, recursively through dataclass
    fields and ``dict[str, Dataclass]`` fields (Hydra's ``+key=value`` can slip them past struct
    mode). The message names the full dotted key."""
    hints = typing.get_type_hints(schema)
    names = {f.name for f in dataclasses.fields(schema)}
    for key in node.keys():
        if key not in names:
            raise ValueError(f"{path}{key}: unknown config key (allowed: {sorted(names)})")
        value = node[key]
        if not isinstance(value, DictConfig):
            continue
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            check_keys(value, hint, f"{path}{key}.")
        elif typing.get_origin(hint) is dict:
            item_type = typing.get_args(hint)[1]
            if dataclasses.is_dataclass(item_type):
                for name, item in value.items():
                    if isinstance(item, DictConfig):
                        check_keys(item, item_type, f"{path}{key}.{name}.")


def to_dataclass(cfg: DictConfig, schema: type):
    """Check the keys, then build and validate the dataclasses (``ValueError`` naming the field)."""
    check_keys(cfg, schema)
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, schema):
        raise ValueError(f"config: expected a {schema.__name__}, got {type(obj).__name__}")
    return obj


def to_config(cfg: DictConfig) -> TrainConfig:
    """:func:`to_dataclass` for the main job's :class:`TrainConfig`."""
    return to_dataclass(cfg, TrainConfig)


def with_logger(schema: type) -> type:
    """``schema`` with a ``logger`` field (:class:`~torchrl_nsg.config.LoggerConfig`, default
    csv) when it has none, so every entry point takes ``logger.backend=...`` (a subclass: the
    figure's ``run`` sees its own schema's fields, and ``logger`` is not part of the run hash)."""
    if any(f.name == "logger" for f in dataclasses.fields(schema)):
        return schema
    return dataclasses.make_dataclass(
        schema.__name__,
        [("logger", LoggerConfig, dataclasses.field(default_factory=LoggerConfig))],
        bases=(schema,),
        namespace={"__doc__": schema.__doc__, "__module__": schema.__module__},
    )
