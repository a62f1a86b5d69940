"""What the figure experiments share: the chapter-4 learners, run hashes, logging and outputs.

No figure module imports another figure's module; what two of them need lives here (see
docs/design.md, *Layers*); their population runners and chain samplers are
:mod:`torchrl_nsg.populations`. Outputs go through :mod:`torchrl_nsg._io`: every CSV, JSON
and PNG is written to a temporary file and renamed atomically, so a killed run never leaves a
truncated file behind.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from torchrl_nsg._io import (
    atomic_savefig,
    atomic_write_csv,
    atomic_write_json,
    canonical_json,
    config_hash,
)
from torchrl_nsg.modules import FinitePolicy
from torchrl_nsg.objectives import build_loss
from torchrl_nsg.objectives.common import StreamingLoss
from torchrl_nsg.populations import env_slices, plateau_extent, record_grid
from torchrl_nsg.training import threads

__all__ = [
    "CHAPTER4_LEARNERS",
    "NOT_HASHED",
    "chapter4_loss",
    "choose_step_size",
    "env_slices",
    "log_summary",
    "make_logger",
    "plateau_extent",
    "pyplot",
    "record_grid",
    "run_hash",
    "save_figure",
    "threads",
    "write_csv",
    "write_json",
]


#: the chapter-4 learners of figs 4.3-4.5, λ = 0 (key -> the registry's name and its fixed
#: arguments; ``konda_v`` and ``actor_critic_v`` are the two figures' names of one learner)
CHAPTER4_LEARNERS: dict[str, tuple[str, dict[str, Any]]] = {
    "lslsd_none": ("lslsd_pg", {"baseline": "none", "lam": 0.0}),
    "lslsd_b": ("lslsd_pg", {"baseline": "b", "lam": 0.0}),
    "lslsd_b_star": ("lslsd_pg", {"baseline": "b_star", "lam": 0.0}),
    "gpomdp_v": ("gpomdp", {"baseline": "value"}),
    "konda_v": ("konda_ac", {"lam_w": 0.0}),
    "actor_critic_v": ("konda_ac", {"lam_w": 0.0}),
}


def chapter4_loss(name: str, policy: FinitePolicy, gamma: float, beta: float) -> StreamingLoss:
    """The learner ``name`` of :data:`CHAPTER4_LEARNERS` for ``policy``: LSLSD(0)-PG (ch. 4.3,
    forgetting β on A, B, c, n and the baseline's statistics), GPOMDP:V (discount γ, the
    running mean forgotten at β) or Konda's actor-critic:V (discount γ, forgetting β), built
    through :func:`~torchrl_nsg.objectives.build_loss`."""
    if name not in CHAPTER4_LEARNERS:
        raise ValueError(f"algorithms: unknown algorithm {name!r}")
    algo, fixed = CHAPTER4_LEARNERS[name]
    rates = {
        "lslsd_pg": {"beta": beta},
        "gpomdp": {"gamma": gamma, "mean_forgetting": beta},
        "konda_ac": {"gamma": gamma, "beta": beta},
    }
    return build_loss(algo, policy, **fixed, **rates[algo])


def choose_step_size(rows: list[dict], group: Callable[[dict], Any], lr: str) -> dict[Any, float]:
    """The step-size rule of the sweeps on held-out MDPs (main job, model-free NSG): per
    ``group(row)``, the step size ``row[lr]`` with the largest ``success_rate`` averaged over
    its rows, then the fewest ``steps_to_success_median`` (averaged; ``inf``: never), then the
    smaller step size.

    Examples:
        >>> rows = [{"a": "x", "lr": 1.0, "success_rate": 0.9, "steps_to_success_median": 5}]
        >>> rows += [{"a": "x", "lr": 3.0, "success_rate": 0.9, "steps_to_success_median": 2}]
        >>> choose_step_size(rows, lambda r: r["a"], "lr")
        {'x': 3.0}
    """
    acc: dict[Any, dict[float, list[dict]]] = {}
    for r in rows:
        acc.setdefault(group(r), {}).setdefault(r[lr], []).append(r)

    def rank(item: tuple[float, list[dict]]) -> tuple:
        value, rs = item
        success = sum(r["success_rate"] for r in rs) / len(rs)
        steps = sum(r["steps_to_success_median"] for r in rs) / len(rs)
        return (round(success, 12), -steps, -value)

    return {g: max(by_lr.items(), key=rank)[0] for g, by_lr in acc.items()}


#: config fields that change neither a run's numbers nor its outputs' meaning (display, logging,
#: checkpoint cadence) or that only extend it (``steps``, ``episodes``: the figures' own
#: checkpoints refuse a shorter rerun).
NOT_HASHED = (
    "progress",
    "plot",
    "resume",
    "checkpoint_every",
    "steps",
    "episodes",
    "logger",
    "cache_dir",
    "checkpoint_dir",
)


def _off_default(config: Any) -> Any:
    """``config`` with every dataclass field at its default left out, nested dataclasses (also
    inside mappings and lists) reduced the same way; anything else as it is."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        out = {}
        for f in dataclasses.fields(config):
            value = getattr(config, f.name)
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:  # no default: always hashed
                out[f.name] = _off_default(value)
                continue
            if canonical_json(value) != canonical_json(default):
                out[f.name] = _off_default(value)
        return out
    if isinstance(config, dict):
        return {k: _off_default(v) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [_off_default(v) for v in config]
    return config


def run_hash(config: object, *, keep_defaults: bool = False) -> str:
    """The config hash that binds a run directory and its checkpoints: :data:`NOT_HASHED`
    fields left out (a dataclass or mapping), and so is every dataclass field at its default
    (nested configs too), so that a field added later with a default keeps the hash of every
    run that does not set it. A config with every field off its default hashes as before this
    rule; ``keep_defaults=True`` gives that earlier hash (defaults included) for any config.

    Examples:
        >>> from torchrl_nsg.experiments.fig5_1 import Fig51Config
        >>> run_hash(Fig51Config()) == run_hash({})
        True
        >>> run_hash(Fig51Config(n_shade=9)) == run_hash({"n_shade": 9})
        True
    """
    if dataclasses.is_dataclass(config):
        config = (
            {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
            if keep_defaults
            else _off_default(config)
        )
    if isinstance(config, dict):
        config = {k: v for k, v in config.items() if k not in NOT_HASHED}
    return config_hash(config)


def make_logger(cfg: Any, out_dir: str | os.PathLike, exp_name: str):
    """The run's ``torchrl.record.loggers`` logger for a :class:`~torchrl_nsg.config.LoggerConfig`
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


def write_csv(path: str | os.PathLike, header: Sequence[str], rows: Sequence[Sequence]) -> None:
    """Atomic CSV (a killed run leaves the old file or none, never a truncated one)."""
    atomic_write_csv(path, header, rows)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomic JSON (indent 2)."""
    atomic_write_json(path, obj)


def pyplot():
    """``matplotlib.pyplot`` on the file-only Agg backend (the figures are written, never
    shown), imported when a figure is drawn, not when its module is."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 110) -> None:
    """Atomic PNG of a matplotlib figure, then close it."""
    import matplotlib.pyplot as plt

    atomic_savefig(fig, Path(path), dpi=dpi)
    plt.close(fig)
