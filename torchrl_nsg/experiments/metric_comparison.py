"""The exact-metric comparison (thesis ch. 5.5, and fig 3.3's plateau on Kakade's MDP).

Every algo (metric I, F̄_a or F_sa with a step rule) runs on every env as one population per
(env, algo) pair, through :func:`torchrl_nsg.training.train_online`.

Step sizes: each metric is compared at its best. A fixed α shared by the metrics would favour the
metric with the largest G⁻¹ (F_sa ≥ F̄_a gives NSG the shorter step), so each algo's default α
(``conf/algo/*.yaml``) is the one :func:`lr_sweep` chooses (:func:`choose_lrs`: largest success
rate, then fewest median steps to success, then the smaller α) on the default random10 env drawn
with a held-out seed (seed 1000, 100 MDPs of 10 states, 1000 steps), over
α ∈ {0.1, 0.3, 1, 3, 10, 30}: ``python trainers/train.py 'sweep_lrs=[0.1,0.3,1,3,10,30]'``.
Measured: PG α = 10 (success .76, median 3 steps; α = 30: .73), Kakade α = 3 (success 1.00,
median 2 steps; α ≥ 3 all median 2), NSG α = 10 (success 1.00, median 2 steps; α = 3: 5 steps).
The exact-R line search of :class:`ExactMetricLoss` (on by default) keeps the large steps safe.

Writes into ``out_dir``:
``metrics.csv`` (population statistics per recorded step), ``summary.json`` (headline numbers),
``learning_curves.png`` (each written atomically, once, at the end), the per-pair checkpoints
under ``checkpoints/`` (:func:`run`: a rerun resumes from them) and the logger's scalars under
``logs/`` (``logger.backend``); the step-size sweep writes ``sweep.csv``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import torch

from torchrl_nsg.config import AlgoConfig, EnvConfig, TrainConfig
from torchrl_nsg.experiments._common import (
    choose_step_size,
    driver,
    make_logger,
    pyplot,
    save_figure,
    write_csv,
    write_json,
)
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import build_loss
from torchrl_nsg.populations import env_population, plateau_extent, steps_to_threshold
from torchrl_nsg.training import PopulationSGD, threads, train_online

__all__ = [
    "choose_lrs",
    "format_sweep",
    "format_table",
    "lr_sweep",
    "run",
    "write_sweep",
]

#: envs drawn from a generator (a held-out seed gives new MDPs): the step-size sweep runs on these
GENERATED = ("torus", "random_mdp", "gamma_trap_three_state")


def _learners(algo: AlgoConfig, P, R, features, theta0) -> tuple[SigmoidPolicy, torch.nn.Module]:
    """Sigmoid policies ``[N]`` from ``theta0 [N, n]`` and their exact-metric loss on ``P, R
    [N, S, 2, S]``, ``features [N, S, n]`` (``algo``'s metric, step rule and logit bound)."""
    policy = SigmoidPolicy(features.shape[-1], population_shape=(theta0.shape[0],), theta0=theta0)
    kw = dict(metric=algo.metric, step_rule=algo.step_rule, logit_bound=algo.logit_bound)
    return policy, build_loss("exact_metric", policy, P, R, features, **kw)


def run_pair(
    env: EnvConfig,
    algo: AlgoConfig,
    cfg: TrainConfig,
    logger=None,
    tag: str = "",
    checkpoint_path: str | Path | None = None,
):
    """One (env, algo) population through :func:`~torchrl_nsg.training.train_online`; with
    ``checkpoint_path`` it checkpoints every ``cfg.checkpoint_every`` steps (and at the end),
    bound to the pair's config, and resumes from there (``cfg.resume``)."""
    mdp, theta0, (lo, hi) = env_population(env)
    policy, loss = _learners(algo, mdp.P, mdp.R, mdp.features, theta0)
    opt = torch.optim.SGD(policy.parameters(), lr=algo.lr)
    t0 = time.perf_counter()
    hist = train_online(
        loss,
        opt,
        steps=env.steps,
        record=("average_reward", "diverged"),
        record_every=cfg.record_every,
        logger=logger,
        log_every=cfg.logger.log_every,
        log_prefix=f"{tag}/",
        progress=cfg.progress,
        desc=tag,
        checkpoint_path=checkpoint_path,
        checkpoint_every=cfg.checkpoint_every,
        config={"env": env, "algo": algo, "record_every": cfg.record_every},  # binds the file
        resume=cfg.resume,
    )
    wall = time.perf_counter() - t0
    R = hist["average_reward"]  # [K, N]
    normalized = (R - lo) / (hi - lo)
    to_success = steps_to_threshold(normalized, hist["step"], env.success_threshold)
    final = normalized[-1]
    summary = {
        "final_reward_mean": R[-1].mean().item(),
        "final_reward_median": R[-1].median().item(),
        "final_normalized_mean": final.mean().item(),
        "success_rate": (final > env.success_threshold).double().mean().item(),
        "steps_to_success_median": torch.nanmedian(to_success).item()
        if bool(torch.isfinite(to_success).any())
        else None,
        "reached_success": int(torch.isfinite(to_success).sum().item()),
        "plateau_extent_mean": plateau_extent(normalized).mean().item(),
        "diverged": int(hist["diverged"][-1].sum().item()),
        "population": env.population,
        "steps": env.steps,
        "lr": algo.lr,
        "step_rule": algo.step_rule,
        "wall_time_s": wall,
        "reward_range": [lo, hi],
    }
    return hist["step"], normalized, R, summary


def format_table(summary: dict) -> str:
    rows = [
        ("env", "algo", "α", "final R", "norm R", "success", "steps to success", "PE", "diverged")
    ]
    for env_name, algos in summary.items():
        for algo_name, s in algos.items():
            med = s["steps_to_success_median"]
            rows.append(
                (
                    env_name,
                    algo_name,
                    f"{s['lr']:g}",
                    f"{s['final_reward_mean']:.4f}",
                    f"{s['final_normalized_mean']:.3f}",
                    f"{s['success_rate']:.2f}",
                    "never"
                    if med is None
                    else f"{med:.0f} ({s['reached_success']}/{s['population']})",
                    f"{s['plateau_extent_mean']:.3f}",
                    str(s["diverged"]),
                )
            )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(
        "α: each algo's own step size (conf/algo/*.yaml, chosen by a sweep on held-out MDPs: "
        "torchrl_nsg/experiments/metric_comparison.py), so the metrics are compared at their best"
    )
    return "\n".join(lines)


def _plot(curves: dict, path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 4), squeeze=False)
    for ax, (env_name, algos) in zip(axes[0], curves.items(), strict=True):
        for algo_name, (steps, norm) in algos.items():
            mean = norm.mean(-1)
            (line,) = ax.plot(steps, mean, label=algo_name)
            if norm.shape[-1] > 1:
                lo, hi = norm.quantile(0.1, dim=-1), norm.quantile(0.9, dim=-1)
                ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.15)
        ax.set_title(env_name)
        ax.set_xlabel("step")
        ax.set_ylabel("normalized average reward")
        ax.set_ylim(-0.02, 1.02)
        ax.set_xscale("symlog", linthresh=10)
        ax.set_xlim(left=0)
        ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


METRICS_HEADER = (
    "env",
    "algo",
    "step",
    "reward_mean",
    "normalized_mean",
    "normalized_q10",
    "normalized_q90",
    "success_rate",
)


@driver(lambda cfg: cfg.threads or None)
def run(cfg: TrainConfig, out_dir: Path) -> dict:
    """Run every (env, algo) pair; write the outputs into ``out_dir``; return the summary.

    Each pair checkpoints to ``<out_dir>/checkpoints/<env>__<algo>.pt`` (every
    ``cfg.checkpoint_every`` steps, and when it ends), so a killed run, rerun in the same
    directory, resumes where it stopped: finished pairs are read back, the interrupted one goes
    on from its last checkpoint (the same numbers as an uninterrupted run; ``wall_time_s`` is
    the resumed part's). The outputs are written once, at the end, each atomically. Runs
    with ``cfg.threads`` torch threads (0: torch's default), restored after."""
    logger = make_logger(cfg.logger, out_dir, "metric_comparison")
    summary: dict = {}
    curves: dict = {}
    rows: list[list] = []
    for env_name, env in cfg.envs.items():
        summary[env_name], curves[env_name] = {}, {}
        for algo_name, algo in cfg.algos.items():
            label = algo.label or algo_name
            ckpt = out_dir / "checkpoints" / f"{env_name}__{algo_name}.pt"
            ckpt.parent.mkdir(exist_ok=True)
            steps, norm, R, s = run_pair(env, algo, cfg, logger, f"{env_name}/{label}", ckpt)
            summary[env_name][label] = s
            curves[env_name][label] = (steps, norm)
            q10, q90 = norm.quantile(0.1, dim=-1), norm.quantile(0.9, dim=-1)
            succ = (norm > env.success_threshold).double().mean(-1)
            for k in range(len(steps)):
                stats = (R[k].mean(), norm[k].mean(), q10[k], q90[k])
                rows.append(
                    [env_name, label, int(steps[k]), *(f"{x:.8g}" for x in stats), f"{succ[k]:.4g}"]
                )
    write_csv(out_dir / "metrics.csv", METRICS_HEADER, rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(curves, out_dir / "learning_curves.png")
    return summary


def lr_sweep(cfg: TrainConfig) -> list[dict]:
    """Every algo × every α of ``cfg.sweep_lrs`` on each generated env (:data:`GENERATED`) drawn
    with ``seed + sweep_seed_offset``: one population of ``len(sweep_lrs) × population``
    learners per (env, algo), every α on the same held-out MDPs, the algo's own step rule and
    ``env.steps`` steps. Rows: env, algo, lr, success rate, median steps to success, final
    normalized R (mean)."""
    rows = []
    lrs = torch.tensor(cfg.sweep_lrs, dtype=torch.float64)
    K = len(cfg.sweep_lrs)
    for env_name, env in cfg.envs.items():
        if env.name not in GENERATED:
            continue
        held = dataclasses.replace(env, seed=env.seed + cfg.sweep_seed_offset)
        mdp, theta0, (lo, hi) = env_population(held)
        N, big = env.population, mdp.repeat(K)  # every α on the same MDPs, copy-major
        for algo_name, algo in cfg.algos.items():
            policy, loss = _learners(algo, big.P, big.R, big.features, theta0.repeat(K, 1))
            opt = PopulationSGD(policy.parameters(), lrs.repeat_interleave(N))
            hist = train_online(loss, opt, steps=env.steps, record=("average_reward",))
            norm = ((hist["average_reward"] - lo) / (hi - lo)).reshape(-1, K, N)
            for k, lr in enumerate(cfg.sweep_lrs):
                to = steps_to_threshold(norm[:, k], hist["step"], env.success_threshold)
                success = (norm[-1, k] > env.success_threshold).double().mean().item()
                med = torch.nanmedian(to).item() if bool(torch.isfinite(to).any()) else math.inf
                rows.append(
                    {
                        "env": env_name,
                        "algo": algo.label or algo_name,
                        "lr": lr,
                        "success_rate": success,
                        "steps_to_success_median": med,
                        "final_normalized_mean": norm[-1, k].mean().item(),
                    }
                )
    return rows


def write_sweep(cfg: TrainConfig, out_dir: str | Path) -> list[dict]:
    """:func:`lr_sweep` (with ``cfg.threads``), its rows written atomically to
    ``<out_dir>/sweep.csv`` with the chosen α per algo marked (``chosen``); returns the rows."""
    with threads(cfg.threads or None):
        rows = lr_sweep(cfg)
    choice = choose_lrs(rows)
    keys = ("env", "algo", "lr", "success_rate", "steps_to_success_median", "final_normalized_mean")
    write_csv(
        Path(out_dir) / "sweep.csv",
        (*keys, "chosen"),
        [[r[k] for k in keys] + [int(choice.get(r["algo"]) == r["lr"])] for r in rows],
    )
    return rows


def choose_lrs(rows: list[dict]) -> dict[str, float]:
    """Per algo, the α by :func:`~torchrl_nsg.experiments._common.choose_step_size`: the
    largest success rate averaged over the swept envs, then the fewest median steps to success
    (averaged), then the smaller α."""
    return choose_step_size(rows, lambda r: r["algo"], "lr")


def format_sweep(rows: list[dict], choice: dict[str, float]) -> str:
    lines = ["env       algo        lr        success  median steps to success  final norm R"]
    for r in rows:
        mark = " *" if choice.get(r["algo"]) == r["lr"] else ""
        med = r["steps_to_success_median"]
        lines.append(
            f"{r['env']:<9} {r['algo']:<11} {r['lr']:<9g} {r['success_rate']:<8.2f} "
            f"{'never' if med == float('inf') else f'{med:.0f}':<24} "
            f"{r['final_normalized_mean']:.3f}{mark}"
        )
    return "\n".join(lines)
