"""Figures 5.3–5.5: the random-MDP study of thesis ch. 5.5 (exact-metric learners).

For every |S| in ``sizes`` (thesis: 3, 6, 10, 15, 20, 25, 30, 40), ``n_mdps`` random MDPs of
ch. 5.5.1 (:func:`torchrl_nsg.envs.generators.random_mdp`: random p, r normalized so that
min_θ R = 0 and max_θ R = 1, features ψ(i) ~ N(0, I) and θ0 ~ N(0, I) per MDP; thesis: 900) are
learned by θ := θ + α G(θ)⁺∇R(θ) with the exact direction for each metric G ∈ {F_sa (NSG), F̄_a
(Kakade), I (PG), -H̃ (pseudo-Newton)} (:class:`torchrl_nsg.objectives.ExactMetricLoss`). All
MDPs of one size form one population (a leading batch dim), and every metric sees the same MDPs.

Readings taken (the thesis gives neither its step sizes nor its horizon T):

* **Step rule** — one rule for all four metrics: a fixed metric length, ``‖Δθ‖_G = ε``
  (``step_rule="metric_length"``: Δθ = ε G⁺∇R / ‖G⁺∇R‖_G), with one ε shared by the metrics, so
  that the comparison is between directions and geometries rather than step-size tunings; the
  monotone line search of :class:`ExactMetricLoss` halves a step that would lower R (it never
  changes an ascending step) and logits are kept in |θᵀψ| ≤ 50 (DESIGN.md). ε and T are chosen
  by the sensitivity sweep (``sweep_*``): a grid of ε × T on ``sweep_mdps`` MDPs of each
  ``sweep_sizes`` drawn with a different seed from the study's MDPs; the summary reports the
  whole grid. Measured (|S| ∈ {10, 30}, 100 MDPs, ε ∈ {0.03, 0.1, 0.3, 1}, T ∈ {30, 100, 300}):
  the success rate averaged over sizes and metrics is largest at ε = 0.3, T = 300 (0.94; ε = 1:
  0.94, ε = 0.1: 0.93, ε = 0.03: 0.90 at T = 300). NSG and Kakade reach 100 % by T = 100 for
  ε ≥ 0.1; PG and Newton still gain up to T = 300 (PG: 0.72 → 0.79 at |S| = 30, ε = 0.3),
  hence the defaults ε = 0.3, T = 300.
* **Success** — R(θ_T) > 0.95 (ch. 5.5.2; R is normalized to [0, 1]).
* **Plateau extent** — PE = Σ_{t=1}^{T-1} |R(θ_{t+1}) − 2R(θ_t) + R(θ_{t−1})| of the recorded
  curve (every step), :func:`torchrl_nsg.experiments.exact_metrics.plateau_extent`.
* **Fig 5.3** — "six episodes on (p_k, r_k, ψ_k,1) and (p_k, r_k, ψ_k,2)" at |S| = 30: one MDP
  (p, r), ``example_features`` feature sets ψ, ``example_theta0`` initial θ0 per feature set.

Writes ``fig5_3.png`` (example learning curves), ``fig5_4.png`` (success rate per |S|),
``fig5_5.png`` (mean PE per |S|), ``fig5_4_5.csv`` (the tables), ``fig5_3.csv`` (the example
curves), ``sweep.csv`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.experiments.exact_metrics import plateau_extent
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import ExactMetricLoss
from torchrl_nsg.objectives.exact_metric import METRICS, STEP_RULES
from torchrl_nsg.training import train_online

__all__ = ["Fig53Config", "PopulationSGD", "learn", "run"]

#: plot labels, thesis order
LABELS = {"nsg": "NSG (F_sa)", "kakade": "Kakade (F_a)", "identity": "PG (I)", "newton": "Newton"}


def _positive_ints(name: str, values: list[int], low: int = 1) -> None:
    if not values or any(not isinstance(v, int) or v < low for v in values):
        raise ValueError(f"{name}: must be a non-empty list of integers >= {low}, got {values!r}")


@dataclass
class Fig53Config:
    """Sizes, population, metrics, the shared step rule and the sweep grid (defaults: thesis
    scale; ``lr`` = ε and ``steps`` = T as chosen by the sweep, see the module docstring)."""

    sizes: list[int] = field(default_factory=lambda: [3, 6, 10, 15, 20, 25, 30, 40])
    n_mdps: int = 900
    metrics: list[str] = field(default_factory=lambda: ["nsg", "kakade", "identity", "newton"])
    step_rule: str = "metric_length"
    lr: float = 0.3
    steps: int = 300
    success_threshold: float = 0.95
    logit_bound: float = 50.0
    seed: int = 0
    threads: int = 1
    run_study: bool = True
    # fig 5.3
    example_size: int = 30
    example_features: int = 2
    example_theta0: int = 3
    # sensitivity sweep of ε × T
    run_sweep: bool = True
    sweep_sizes: list[int] = field(default_factory=lambda: [10, 30])
    sweep_mdps: int = 100
    sweep_lrs: list[float] = field(default_factory=lambda: [0.03, 0.1, 0.3, 1.0])
    sweep_steps: list[int] = field(default_factory=lambda: [30, 100, 300])
    plot: bool = True

    def __post_init__(self) -> None:
        _positive_ints("sizes", self.sizes, 2)
        _positive_ints("sweep_sizes", self.sweep_sizes, 2)
        _positive_ints("sweep_steps", self.sweep_steps)
        for name in ("n_mdps", "steps", "sweep_mdps", "example_features", "example_theta0"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if not isinstance(self.example_size, int) or self.example_size < 2:
            raise ValueError(f"example_size: must be an integer >= 2, got {self.example_size!r}")
        if not self.metrics or set(self.metrics) - set(METRICS):
            raise ValueError(f"metrics: must be among {sorted(METRICS)}, got {self.metrics!r}")
        if self.step_rule not in STEP_RULES:
            raise ValueError(
                f"step_rule: must be one of {list(STEP_RULES)}, got {self.step_rule!r}"
            )
        check_positive("lr", self.lr)
        check_positive("logit_bound", self.logit_bound)
        check_in_range(
            "success_threshold",
            self.success_threshold,
            0.0,
            1.0,
            low_inclusive=False,
            high_inclusive=False,
        )
        if not self.sweep_lrs:
            raise ValueError("sweep_lrs: must be a non-empty list")
        for i, v in enumerate(self.sweep_lrs):
            check_positive(f"sweep_lrs[{i}]", v)
        if not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(
                f"threads: must be an integer >= 0 (0: torch's default), got {self.threads!r}"
            )


class PopulationSGD(torch.optim.Optimizer):
    """Plain SGD, θ := θ − lr·∇, with one learning rate per learner: ``lr[*pop]`` broadcast over
    the trailing parameter dim (so a grid of step sizes is one population)."""

    def __init__(self, params, lr: torch.Tensor) -> None:
        super().__init__(params, {"lr": lr})

    @torch.no_grad()
    def step(self, closure=None):
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is not None:
                    p.sub_(group["lr"].to(p.dtype).unsqueeze(-1) * p.grad)


def learn(
    P: torch.Tensor,
    R: torch.Tensor,
    features: torch.Tensor,
    theta0: torch.Tensor,
    metric: str,
    lr: float | torch.Tensor,
    steps: int,
    *,
    step_rule: str = "metric_length",
    logit_bound: float = 50.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """One population of exact-metric learners: ``P, R [N, S, 2, S]``, ``features [N, S, S]``,
    ``theta0 [N, S]``, ``lr`` scalar or ``[N]``. Returns the curves R(θ_t) ``[steps + 1, N]``
    and counters (``wall_time_s``, ``rejected_steps``, ``diverged``)."""
    N, S = theta0.shape
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=theta0)
    loss = ExactMetricLoss(
        policy, P, R, features, metric=metric, step_rule=step_rule, logit_bound=logit_bound
    )
    lr_t = torch.as_tensor(lr, dtype=torch.float64).expand(N).clone()
    opt = PopulationSGD(policy.parameters(), lr_t)
    t0 = time.perf_counter()
    hist = train_online(loss, opt, steps=steps, record=("average_reward", "diverged"))
    wall = time.perf_counter() - t0
    info = {
        "wall_time_s": wall,
        "rejected_steps": int(loss.rejected_steps.sum()),
        "diverged": int(hist["diverged"][-1].sum()),
    }
    return hist["average_reward"], info


def _mdps(S: int, N: int, seed: int):
    return random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(seed))


def _stats(curve: torch.Tensor, threshold: float) -> dict[str, float]:
    """Success rate and mean PE (with standard errors) of ``curve[T+1, N]``."""
    N = curve.shape[-1]
    ok = (curve[-1] > threshold).double()
    pe = plateau_extent(curve)
    p = ok.mean().item()
    return {
        "success_rate": p,
        "success_se": math.sqrt(max(p * (1 - p), 0.0) / N),
        "pe_mean": pe.mean().item(),
        "pe_se": (pe.std().item() / math.sqrt(N)) if N > 1 else 0.0,
        "final_reward_mean": curve[-1].mean().item(),
    }


def sweep(cfg: Fig53Config) -> tuple[list[dict], dict[str, float]]:
    """ε × T grid: for each sweep size and metric one population of ``len(sweep_lrs) ×
    sweep_mdps`` learners (every ε on the same MDPs), run for max(sweep_steps) steps; success and
    PE are read at each T of ``sweep_steps`` from the same curves (a shorter run is a prefix of
    a longer one). Returns the rows and the wall time per ``"|S|/metric"``."""
    rows = []
    walls: dict[str, float] = {}
    lrs = torch.tensor(cfg.sweep_lrs, dtype=torch.float64)
    K, M, T = len(cfg.sweep_lrs), cfg.sweep_mdps, max(cfg.sweep_steps)
    for S in cfg.sweep_sizes:
        mdp = _mdps(S, M, 10_000 + 1000 * cfg.seed + S)  # not the study's MDPs

        def rep(t: torch.Tensor) -> torch.Tensor:
            return t.unsqueeze(0).expand(K, *t.shape).reshape(K * M, *t.shape[1:])

        for metric in cfg.metrics:
            curve, info = learn(
                rep(mdp.P),
                rep(mdp.R),
                rep(mdp.features),
                rep(mdp.theta0),
                metric,
                lrs.repeat_interleave(M),
                T,
                step_rule=cfg.step_rule,
                logit_bound=cfg.logit_bound,
            )
            curve = curve.reshape(T + 1, K, M)
            for k, lr in enumerate(cfg.sweep_lrs):
                for horizon in sorted(cfg.sweep_steps):
                    s = _stats(curve[: horizon + 1, k], cfg.success_threshold)
                    rows.append({"n_states": S, "metric": metric, "lr": lr, "steps": horizon, **s})
            walls[f"{S}/{metric}"] = info["wall_time_s"]
    return rows, walls


def _sweep_choice(rows: list[dict], metrics: list[str]) -> dict:
    """Per (ε, T): the success rate averaged over sizes and metrics, and its minimum over
    metrics; the grid point with the largest mean (ties: smaller T, then smaller ε)."""
    table: dict[tuple[float, int], list[float]] = {}
    per_metric: dict[tuple[float, int], dict[str, list[float]]] = {}
    for r in rows:
        key = (r["lr"], r["steps"])
        table.setdefault(key, []).append(r["success_rate"])
        per_metric.setdefault(key, {}).setdefault(r["metric"], []).append(r["success_rate"])
    scored = []
    for key, vals in table.items():
        mins = min(sum(v) / len(v) for v in per_metric[key].values())
        scored.append((sum(vals) / len(vals), mins, key))
    best = max(scored, key=lambda x: (round(x[0], 6), -x[2][1], -x[2][0]))
    return {
        "mean_success_by_lr_steps": {
            f"lr={k[0]:g},T={k[1]}": m for m, _, k in sorted(scored, key=lambda x: x[2])
        },
        "min_over_metrics_by_lr_steps": {
            f"lr={k[0]:g},T={k[1]}": mn for _, mn, k in sorted(scored, key=lambda x: x[2])
        },
        "best": {"lr": best[2][0], "steps": best[2][1], "mean_success": best[0]},
    }


def study(cfg: Fig53Config) -> tuple[dict, dict]:
    """Success rate and PE per (|S|, metric): ``(table, timing)``."""
    table: dict = {}
    timing: dict = {}
    for S in cfg.sizes:
        mdp = _mdps(S, cfg.n_mdps, 1000 * cfg.seed + S)
        table[S], timing[S] = {}, {}
        for metric in cfg.metrics:
            curve, info = learn(
                mdp.P,
                mdp.R,
                mdp.features,
                mdp.theta0,
                metric,
                cfg.lr,
                cfg.steps,
                step_rule=cfg.step_rule,
                logit_bound=cfg.logit_bound,
            )
            table[S][metric] = {**_stats(curve, cfg.success_threshold), **info}
            timing[S][metric] = info["wall_time_s"]
        if "nsg" in cfg.metrics and "kakade" in cfg.metrics:
            table[S]["nsg_minus_kakade_success"] = (
                table[S]["nsg"]["success_rate"] - table[S]["kakade"]["success_rate"]
            )
    return table, timing


def examples(cfg: Fig53Config) -> dict[str, torch.Tensor]:
    """Fig 5.3: one MDP (p, r) of ``example_size`` states, ``example_features`` feature sets and
    ``example_theta0`` θ0 each -> curves ``[steps + 1, F·K]`` per metric."""
    S, F, K = cfg.example_size, cfg.example_features, cfg.example_theta0
    g = torch.Generator().manual_seed(20_000 + cfg.seed)
    mdp = random_mdp(S, generator=g)
    feats = torch.randn(F, S, S, generator=g, dtype=torch.float64)
    theta0 = torch.randn(F, K, S, generator=g, dtype=torch.float64)
    N = F * K
    P = mdp.P.expand(N, *mdp.P.shape)
    R = mdp.R.expand(N, *mdp.R.shape)
    phi = feats.unsqueeze(1).expand(F, K, S, S).reshape(N, S, S)
    out = {}
    for metric in cfg.metrics:
        curve, _ = learn(
            P,
            R,
            phi,
            theta0.reshape(N, S),
            metric,
            cfg.lr,
            cfg.steps,
            step_rule=cfg.step_rule,
            logit_bound=cfg.logit_bound,
        )
        out[metric] = curve
    return out


def _slope(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of ys on xs."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx if sxx else 0.0


def run(cfg: Fig53Config, out_dir: str | Path) -> dict:
    """Run the sweep, the study and the fig 5.3 examples; write the outputs; return the summary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    summary: dict = {
        "step_rule": cfg.step_rule,
        "lr": cfg.lr,
        "steps": cfg.steps,
        "n_mdps": cfg.n_mdps,
        "threads": torch.get_num_threads(),
    }
    t_all = time.perf_counter()
    if cfg.run_sweep:
        t0 = time.perf_counter()
        rows, walls = sweep(cfg)
        summary["sweep"] = {
            "sizes": cfg.sweep_sizes,
            "n_mdps": cfg.sweep_mdps,
            "table": rows,
            **_sweep_choice(rows, cfg.metrics),
            "wall_time_by_size_metric_s": walls,
            "wall_time_s": time.perf_counter() - t0,
        }
        with open(out_dir / "sweep.csv", "w", newline="") as fh:
            keys = [
                "n_states",
                "metric",
                "lr",
                "steps",
                "success_rate",
                "success_se",
                "pe_mean",
                "pe_se",
                "final_reward_mean",
            ]
            w = csv.writer(fh)
            w.writerow(keys)
            for r in rows:
                w.writerow([r[k] if not isinstance(r[k], float) else f"{r[k]:.6g}" for k in keys])
    if cfg.run_study:
        t0 = time.perf_counter()
        table, timing = study(cfg)
        wall = time.perf_counter() - t0
        summary["study"] = {str(S): v for S, v in table.items()}
        summary["study_wall_time_s"] = wall
        summary["study_wall_time_by_size_s"] = {str(S): sum(t.values()) for S, t in timing.items()}
        if "nsg" in cfg.metrics and "kakade" in cfg.metrics and len(cfg.sizes) > 1:
            diffs = [table[S]["nsg_minus_kakade_success"] for S in cfg.sizes]
            summary["nsg_minus_kakade_success_slope_per_state"] = _slope(
                [float(S) for S in cfg.sizes], diffs
            )
        with open(out_dir / "fig5_4_5.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(
                [
                    "n_states",
                    "metric",
                    "success_rate",
                    "success_se",
                    "pe_mean",
                    "pe_se",
                    "final_reward_mean",
                    "rejected_steps",
                    "diverged",
                    "wall_time_s",
                ]
            )
            for S in cfg.sizes:
                for m in cfg.metrics:
                    r = table[S][m]
                    w.writerow(
                        [
                            S,
                            m,
                            f"{r['success_rate']:.6g}",
                            f"{r['success_se']:.4g}",
                            f"{r['pe_mean']:.6g}",
                            f"{r['pe_se']:.4g}",
                            f"{r['final_reward_mean']:.6g}",
                            r["rejected_steps"],
                            r["diverged"],
                            f"{r['wall_time_s']:.3f}",
                        ]
                    )
        ex = examples(cfg)
        with open(out_dir / "fig5_3.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["metric", "episode", "step", "average_reward"])
            for m, curve in ex.items():
                for e in range(curve.shape[1]):
                    for t in range(curve.shape[0]):
                        w.writerow([m, e, t, f"{curve[t, e]:.8g}"])
        summary["examples_final_reward"] = {m: c[-1].tolist() for m, c in ex.items()}
        if cfg.plot:
            _plot(cfg, table, ex, out_dir)
    summary["total_wall_time_s"] = time.perf_counter() - t_all
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(cfg: Fig53Config, table: dict, ex: dict, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ex), figsize=(4 * len(ex), 3.4), squeeze=False)
    for ax, (m, curve) in zip(axes[0], ex.items(), strict=True):
        ax.plot(curve.numpy())
        ax.set_title(LABELS.get(m, m))
        ax.set_xlabel("step t")
        ax.set_xscale("symlog", linthresh=10)
        ax.set_xlim(left=0)
        ax.set_ylim(-0.02, 1.02)
    axes[0][0].set_ylabel(r"$R(\theta_t)$")
    fig.suptitle(
        f"fig 5.3: |S| = {cfg.example_size}, {cfg.example_features} feature sets × "
        f"{cfg.example_theta0} θ0"
    )
    fig.tight_layout()
    fig.savefig(out_dir / "fig5_3.png", dpi=110)
    plt.close(fig)
    for name, key, se, ylabel in [
        (
            "fig5_4.png",
            "success_rate",
            "success_se",
            f"success rate (R(θ_T) > {cfg.success_threshold})",
        ),
        ("fig5_5.png", "pe_mean", "pe_se", "mean plateau extent PE"),
    ]:
        fig, ax = plt.subplots(figsize=(5.5, 4))
        for m in cfg.metrics:
            ys = [table[S][m][key] for S in cfg.sizes]
            es = [table[S][m][se] for S in cfg.sizes]
            ax.errorbar(cfg.sizes, ys, yerr=es, marker="o", capsize=3, label=LABELS.get(m, m))
        ax.set_xlabel("|S|")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{cfg.n_mdps} MDPs per size, ‖Δθ‖_G = {cfg.lr:g}, T = {cfg.steps}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)
