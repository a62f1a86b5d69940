"""What the figure experiments share: the chapter-4 learners and the sweeps' step-size rule,
and in one import the plumbing every driver uses: the run hash (:func:`torchrl_nsg._io.run_hash`),
the atomic CSV, JSON and PNG writers of :mod:`torchrl_nsg._io` (a killed run never leaves a
truncated file behind), the loggers (:func:`torchrl_nsg.config.make_logger`) and the
population runners of :mod:`torchrl_nsg.populations`.

No figure module imports another figure's module; what two of them need lives here (see
docs/design.md, *Layers*).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torchrl_nsg._io import NOT_HASHED, pyplot, run_hash, save_figure
from torchrl_nsg._io import atomic_write_csv as write_csv
from torchrl_nsg._io import atomic_write_json as write_json
from torchrl_nsg.config import log_summary, make_logger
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
    "driver",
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


def driver(n_threads: Callable[[Any], int | None]) -> Callable:
    """Make ``body(cfg, out_dir: Path) -> dict`` a figure's ``run(cfg, out_dir)``: ``out_dir`` (a
    path or string) is created, and the body runs with ``n_threads(cfg)`` torch intra-op threads
    (:func:`~torchrl_nsg.training.threads`, restored after; ``None``: torch's setting)."""

    def wrap(body: Callable[[Any, Path], dict]) -> Callable[[Any, str | Path], dict]:
        @functools.wraps(body)
        def run(cfg: Any, out_dir: str | Path) -> dict:
            out_dir = Path(out_dir)
            out_dir.mkdir(parents=True, exist_ok=True)
            with threads(n_threads(cfg)):
                return body(cfg, out_dir)

        return run

    return wrap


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
