"""Deep-policy benchmark: the thesis's estimators on MLP actors against TorchRL's A2C and PPO.

Gymnasium's ``CartPole-v1``, ``Acrobot-v1`` and ``Pendulum-v1``, every algorithm of
:data:`torchrl_nsg.gym_learners.ALGORITHMS` (one entry of ``conf/deep_gym/algo/`` each) on every
env, the same frame budget per env for every algorithm. One run is one learner of
:mod:`torchrl_nsg.gym_learners` (:func:`~torchrl_nsg.gym_learners.train_one`: the env, the
shared networks, the loss and a ``Collector`` loop); this module is config → build → runner →
table and figure (docs/design.md, *Layers*): the configs (:class:`DeepGymConfig`, its
:class:`SweepConfig`), every learner built once before any run (:func:`check_builds`), an
optional learning-rate sweep on seeds apart from the table's (:func:`sweep_lr`), every finished
run kept in ``cache_dir`` under its :func:`run_key` (a killed benchmark resumes; jobs with
``only_algos`` / ``only_envs`` share one cache), the table (:func:`format_table`) and the curves.

The readings (networks, episodes and resets, the reset transition of the γ-free pair,
vectorised chains, the sweep's score, what is measured, how to split the benchmark, the outputs)
are in docs/design.md, *The deep-policy benchmark*; the results in docs/results.md,
*Deep-gym benchmark*.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._io import canonical_json, config_hash, load_or_compute
from torchrl_nsg._validation import check_in_range, check_int, check_list, check_path
from torchrl_nsg.config import LoggerConfig
from torchrl_nsg.episodic import curve, final_return, frames_to_threshold, mean_se
from torchrl_nsg.experiments._common import (
    make_logger,
    save_figure,
    threads,
    write_csv,
    write_json,
)
from torchrl_nsg.gym_learners import (
    ALGORITHMS,
    DeepAlgoConfig,
    GymTaskConfig,
    RunResult,
    build,
    train_one,
)

__all__ = [
    "DeepGymConfig",
    "DeepGymLoggerConfig",
    "SweepConfig",
    "check_builds",
    "format_table",
    "run",
    "run_key",
    "sweep_lr",
    "sweep_score",
]


# ----- config ------------------------------------------------------------------------------------
@dataclass
class SweepConfig:
    """The learning-rate sweep run before the table (docs/design.md, *The deep-policy
    benchmark*)."""

    enabled: bool = True
    #: seeds of the sweep runs (must not overlap any env's table seeds).
    seeds: list[int] = field(default_factory=lambda: [100])
    #: fraction of each env's frame budget a sweep run gets.
    frames_fraction: float = 1.0

    def __post_init__(self) -> None:
        check_list("sweep.seeds", self.seeds, distinct=True, item=lambda n, v: check_int(n, v, 0))
        check_in_range("sweep.frames_fraction", self.frames_fraction, 0.0, 1.0, low_inclusive=False)


def DeepGymLoggerConfig(**kwargs) -> LoggerConfig:
    """Deep-gym's logger config: the shared :class:`~torchrl_nsg.config.LoggerConfig`, logging
    every collected batch by default."""
    return LoggerConfig(**{"log_every": 1, **kwargs})


@dataclass
class DeepGymConfig:
    """Top level of ``trainers/deep_gym.py``: every algorithm runs on every env."""

    envs: dict[str, GymTaskConfig] = field(default_factory=dict)
    algos: dict[str, DeepAlgoConfig] = field(default_factory=dict)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    logger: LoggerConfig = field(default_factory=DeepGymLoggerConfig)
    #: episodes averaged into one point of a curve, the threshold test and the final return.
    window: int = 10
    #: grid points of the learning curves.
    n_points: int = 50
    #: torch intra-op threads (small networks: one is fastest).
    threads: int = 1
    progress: bool = False
    plot: bool = True
    #: where every finished run (table and sweep) is kept (a relative path is under the run
    #: directory; ``None``: nowhere). A rerun reads the finished runs instead of training them
    #: again (a killed benchmark resumes at the run it was in), and jobs given one absolute
    #: ``cache_dir`` share their runs (docs/design.md, *The deep-policy benchmark*).
    cache_dir: str | None = "runs"
    #: run only these envs / algorithms (keys of ``envs`` / ``algos``; empty: all). The table,
    #: curves and sweep cover the selection.
    only_envs: list[str] = field(default_factory=list)
    only_algos: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.envs:
            raise ValueError("envs: at least one env is needed")
        if not self.algos:
            raise ValueError("algos: at least one algorithm is needed")
        for name, keys, pool in (
            ("only_envs", self.only_envs, self.envs),
            ("only_algos", self.only_algos, self.algos),
        ):
            unknown = [k for k in keys if k not in pool]
            if unknown:
                raise ValueError(f"{name}: {unknown} are not among {sorted(pool)}")
        check_path("cache_dir", self.cache_dir, allow_none=True)
        check_int("window", self.window, 1)
        check_int("n_points", self.n_points, 2)
        check_int("threads", self.threads, 1)
        if self.sweep.enabled:
            for name, env in self.envs.items():
                both = set(env.seeds) & set(self.sweep.seeds)
                if both:
                    raise ValueError(
                        f"sweep.seeds: {sorted(both)} are also table seeds of envs.{name}; "
                        "the sweep must use other seeds"
                    )


# ----- the benchmark -----------------------------------------------------------------------------
def check_builds(cfg: DeepGymConfig) -> None:
    """Build every (env, algorithm) learner once before any run, so that a bad estimator
    option is refused (a ValueError naming ``algos.<name>.<field>``) before any work."""
    for task in cfg.envs.values():
        for name, acfg in cfg.algos.items():
            try:
                env, *_ = build(task, acfg, 0, acfg.lr)
            except ValueError as err:
                msg = str(err)
                if msg.startswith(f"{acfg.algo}.") and ": not an argument of " in msg:
                    # the registry's refusal of a keyword: it came from ``options``
                    msg = "options." + msg[len(acfg.algo) + 1 :]
                raise ValueError(f"algos.{name}.{msg}") from None
            except TypeError as err:  # an option the loss does not take
                raise ValueError(f"algos.{name}.options: {err}") from None
            env.close()


def run(cfg: DeepGymConfig, out_dir: str | Path) -> dict:
    """The sweep (if enabled), then every (env, algorithm) on the env's table seeds; writes the
    outputs listed in docs/design.md, *The deep-policy benchmark*, and returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with threads(cfg.threads):
        check_builds(cfg)
        return _run(cfg, out)


def _grid(frames: int, n_points: int) -> torch.Tensor:
    """``n_points`` evenly spaced frame counts up to ``frames`` ``[K]``."""
    return torch.linspace(frames / n_points, frames, n_points).round().long()


#: bump when a change to the learners changes what a cached run holds
RUN_FORMAT = 1


def run_key(task: GymTaskConfig, acfg: DeepAlgoConfig, seed: int, lr: float, frames: int) -> dict:
    """Everything one run's numbers depend on: the env (id, observation and reward scales), the
    algorithm's settings (its label, lr grid and the table's seeds left out), the seed, the lr
    and the frame budget, plus :data:`RUN_FORMAT`."""
    env = {"env_id": task.env_id, "obs_scale": task.obs_scale, "reward_scale": task.reward_scale}
    algo = {k: v for k, v in asdict(acfg).items() if k not in ("label", "lr", "lr_sweep")}
    # fields added later are left out at their defaults: a run keeps the key it had before
    for name, default in (("num_envs", 1), ("anneal_lr", False)):
        if algo[name] == default:
            del algo[name]
    return {
        "env": env,
        "algo": algo,
        "seed": seed,
        "lr": lr,
        "frames": frames,
        "format": RUN_FORMAT,
    }


def _train(
    cfg: DeepGymConfig, task, acfg, seed: int, lr: float, logger, tag: str, cache=None, **kw
):
    """One run through the run cache (:func:`run_key`; a cached run is read, its wall and CPU
    times those of when it ran)."""
    frames = kw.get("frames") or task.frames

    def compute() -> dict:
        res = train_one(
            task,
            acfg,
            seed,
            lr,
            logger=logger,
            tag=tag,
            log_every=cfg.logger.log_every,
            progress=cfg.progress,
            **kw,
        )
        return asdict(res)

    if cache is None:
        return RunResult(**compute())
    key = run_key(task, acfg, seed, lr, frames)
    path = cache / f"{task.env_id}__{acfg.algo}__seed{seed}__{config_hash(key)}.pt"
    return RunResult(**load_or_compute(path, canonical_json(key), compute)[0])


def sweep_score(c: torch.Tensor) -> float:
    """Mean of the curve ``c [K]`` over its second half (points ``K//2 …``; the points before
    the first finished episode, NaN, left out; −inf when there is none)."""
    late = c[c.shape[0] // 2 :]
    late = late[~late.isnan()]
    return float(late.mean()) if late.numel() else -math.inf


def sweep_lr(
    cfg: DeepGymConfig,
    env_name: str,
    task: GymTaskConfig,
    name: str,
    acfg,
    logger,
    cache: Path | None = None,
) -> tuple[float, dict]:
    """The sweep of one algorithm on one env: every lr of ``acfg.lrs`` on ``cfg.sweep.seeds``
    for ``sweep.frames_fraction`` of the budget, scored by :func:`sweep_score` averaged over
    the seeds. Returns the best lr and the sweep's record."""
    frames = max(1, round(task.frames * cfg.sweep.frames_fraction))
    grid = _grid(frames, cfg.n_points)
    scores, walls = {}, {}
    for lr in acfg.lrs:
        vals = []
        for seed in cfg.sweep.seeds:
            tag = f"sweep/{env_name}/{name}/lr{lr:g}/seed{seed}"
            res = _train(cfg, task, acfg, seed, lr, logger, tag, cache, frames=frames)
            vals.append(sweep_score(curve(res, grid, cfg.window)))
            walls.setdefault(f"{lr:g}", []).append(round(res.wall_s, 1))
        scores[f"{lr:g}"] = sum(vals) / len(vals)
    best = max(acfg.lrs, key=lambda v: scores[f"{v:g}"])
    record = {
        "frames": frames,
        "seeds": list(cfg.sweep.seeds),
        "score": scores,
        "wall_s": walls,
        "chosen_lr": best,
    }
    return best, record


def _table_entry(task: GymTaskConfig, acfg, lr: float, results: list, window: int) -> dict:
    ftts = [frames_to_threshold(r, task.threshold, window) for r in results]
    reached = [f for f in ftts if f is not None]
    fins = [final_return(r, window) for r in results]
    fm, fse = mean_se(fins)
    return {
        "label": acfg.label or ALGORITHMS[acfg.algo].label,
        "lr": lr,
        "frames": results[0].frames,
        "seeds": list(task.seeds),
        "threshold": task.threshold,
        "frames_to_threshold": ftts,
        "reached": f"{len(reached)}/{len(ftts)}",
        "mean_frames_to_threshold_reached": sum(reached) / len(reached) if reached else None,
        "final_return_mean": fm,
        "final_return_se": fse,
        "final_return_per_seed": fins,
        "diverged": sum(r.diverged for r in results),
        "wall_s_per_run": [round(r.wall_s, 1) for r in results],
        "cpu_s_per_run": [round(r.cpu_s, 1) for r in results],
        "frames_per_s": round(sum(r.frames for r in results) / sum(r.wall_s for r in results)),
    }


def _run(cfg: DeepGymConfig, out: Path) -> dict:
    t0 = time.perf_counter()
    logger = make_logger(cfg.logger, out, "deep_gym")
    summary: dict = {"window": cfg.window, "threads": cfg.threads, "sweep": {}, "table": {}}
    curves: dict[str, dict[str, torch.Tensor]] = {}
    grids: dict[str, torch.Tensor] = {}
    rows, run_rows = [], []
    cache = None if cfg.cache_dir is None else out / cfg.cache_dir
    for env_name, task in cfg.envs.items():
        if cfg.only_envs and env_name not in cfg.only_envs:
            continue
        grids[env_name] = grid = _grid(task.frames, cfg.n_points)
        curves[env_name] = {}
        summary["sweep"][env_name] = {}
        summary["table"][env_name] = {}
        for name, acfg in cfg.algos.items():
            if cfg.only_algos and name not in cfg.only_algos:
                continue
            lr = acfg.lr
            if cfg.sweep.enabled and len(acfg.lrs) > 1:
                lr, record = sweep_lr(cfg, env_name, task, name, acfg, logger, cache)
                summary["sweep"][env_name][name] = record
            results = []
            for seed in task.seeds:
                tag = f"{env_name}/{name}/seed{seed}"
                res = _train(cfg, task, acfg, seed, lr, logger, tag, cache)
                results.append(res)
                ftt = frames_to_threshold(res, task.threshold, cfg.window)
                run_rows.append(
                    [
                        env_name,
                        name,
                        f"{lr:g}",
                        seed,
                        res.frames,
                        "" if ftt is None else ftt,
                        f"{final_return(res, cfg.window):.2f}",
                        f"{res.wall_s:.1f}",
                        f"{res.cpu_s:.1f}",
                        int(res.diverged),
                    ]
                )
            c = torch.stack([curve(r, grid, cfg.window) for r in results])  # [seeds, K]
            curves[env_name][name] = c
            for k, f in enumerate(grid.tolist()):
                m, se = mean_se(c[:, k].tolist())
                rows.append(
                    [env_name, name, f, f"{m:.3f}", f"{se:.3f}", int((~c[:, k].isnan()).sum())]
                )
            summary["table"][env_name][name] = _table_entry(task, acfg, lr, results, cfg.window)
    summary["total_wall_time_s"] = round(time.perf_counter() - t0, 1)
    header = ["env", "algorithm", "frames", "mean_return", "se_return", "n_seeds"]
    write_csv(out / "deep_gym.csv", header, rows)
    header = ["env", "algorithm", "lr", "seed", "frames", "frames_to_threshold", "final_return"]
    write_csv(out / "deep_gym_runs.csv", [*header, "wall_s", "cpu_s", "diverged"], run_rows)
    write_json(out / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, grids, curves, out / "deep_gym.png")
    return summary


def format_table(summary: dict) -> str:
    """The table as aligned text (one line per env and algorithm)."""
    head = f"{'env':9s} {'algorithm':13s} {'lr':>7s} {'reached':>7s} {'frames to threshold':>22s}"
    lines = [f"{head} {'final return':>15s} {'wall s/run':>10s} {'cpu s/run':>9s}"]
    for env_name, algos in summary["table"].items():
        for name, t in algos.items():
            ftt = ",".join("-" if f is None else str(f) for f in t["frames_to_threshold"])
            fin = f"{t['final_return_mean']:.1f} ± {t['final_return_se']:.1f}"
            wall = sum(t["wall_s_per_run"]) / len(t["wall_s_per_run"])
            cpu = sum(t["cpu_s_per_run"]) / len(t["cpu_s_per_run"])
            lines.append(
                f"{env_name:9s} {name:13s} {t['lr']:7.2g} {t['reached']:>7s} {ftt:>22s} "
                f"{fin:>15s} {wall:10.1f} {cpu:9.1f}"
            )
    return "\n".join(lines)


def _plot(cfg: DeepGymConfig, grids: dict, curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(curves)
    fig, axes = plt.subplots(1, n, figsize=(5.0 * n, 3.8), squeeze=False)
    for ax, (env_name, per_algo) in zip(axes[0], curves.items(), strict=True):
        task = cfg.envs[env_name]
        x = grids[env_name].numpy()
        for name, c in per_algo.items():
            m = c.nanmean(0)
            cnt = (~c.isnan()).sum(0).clamp_min(1)
            dev = (c - m).nan_to_num(0.0)
            se = ((dev**2).sum(0) / (cnt - 1).clamp_min(1)).sqrt() / cnt.sqrt()
            label = cfg.algos[name].label or ALGORITHMS[cfg.algos[name].algo].label
            (line,) = ax.plot(x, m.numpy(), label=label)
            ax.fill_between(
                x, (m - se).numpy(), (m + se).numpy(), alpha=0.2, color=line.get_color()
            )
        ax.axhline(task.threshold, color="gray", lw=0.8, ls="--")
        n = len(task.seeds)
        ax.set_title(f"{task.env_id} ({n} seed{'s' if n != 1 else ''}, mean ± s.e.)")
        ax.set_xlabel("env frames")
        ax.set_ylabel(f"return (last {cfg.window} episodes)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
