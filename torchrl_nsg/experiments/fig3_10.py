"""Figure 3.10: extended NTD against NTD on the three-state MDP with an inadequate policy.

Thesis ch. 3.3.3, "MDP with inadequate policy": on the three-state two-action MDP of tables
3.5/3.6 (:func:`~torchrl_nsg.envs.generators.three_state`; φ(S1) = [1, .1], φ(S2) = [1, 1],
φ(S3) = [1, 10], π(A1|s) = σ(θᵀφ(s))) Proposition 3's condition fails, so the state value is not
the variance-optimal baseline of the NPG estimate; the extended NTD
(:class:`~torchrl_nsg.objectives.ExtendedNTDLoss`, fig 3.9) learns the baseline adjustment B̂ and
"suppresses the variance of the NPG estimates than the normal NTD"
(:class:`~torchrl_nsg.objectives.NTDLoss`). Fig 3.10 shows θ trajectories in the phase plane for
(a) the extended and (b) the normal NTD.

**Readings** (the thesis prints no meta-parameters, horizon or start points for this figure):
γ = .9, β = 1, λ_w = λ_b = 0, α_w = .005, α_b = 3e-5 (the steps under which
``tests/test_extended_ntd.py`` measures the variance reduction with a frozen critic), a learning
TD(0) critic on φ with α_v = .002 (α_v‖φ(S3)‖² ≈ .2: stable), α_θ = 2e-4, 2·10⁴ steps, and
four start points spread over the phase plane. Each start runs ``n_runs`` learners; both
algorithms use the same seeds (env generator ``seed + 1``, actions ``torch.manual_seed(seed)``),
so they see the same randomness (their trajectories separate as their θ differ).

**Variance.** At each grid step of the second half of the run, the across-run variance of ŵ
(unbiased, summed over the two components) per start point, averaged over those steps and the
starts; ``variance_ratio`` = extended / NTD. R(θ) is exact
(:func:`torchrl_nsg.exact.average_reward`); the panels are shaded by R(θ).

**Shapes.** One population of ``n_starts · n_runs`` learners (start-major): θ, ŵ
``[n_starts·n_runs, 2]``, env batch ``[n_starts·n_runs]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._validation import (
    check_in_range,
    check_ints,
    check_positive,
)
from torchrl_nsg.config import StabilityConfig
from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import three_state
from torchrl_nsg.exact import average_reward
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import build_loss
from torchrl_nsg.populations import train_population

__all__ = ["ALGOS", "Fig310Config", "run"]

ALGOS = ("extended_ntd", "ntd")


@dataclass
class Fig310Config(StabilityConfig):
    """Horizon, population, start points and step sizes (see the module docstring)."""

    steps: int = 20_000
    n_runs: int = 10
    n_records: int = 100
    seed: int = 0
    starts: list[list[float]] = field(
        default_factory=lambda: [[0.0, 0.0], [-2.0, 1.0], [-3.0, -0.5], [3.0, 1.0]]
    )
    gamma: float = 0.9
    beta: float = 1.0
    alpha_theta: float = 2e-4
    alpha_w: float = 0.005
    alpha_b: float = 3e-5
    alpha_v: float = 0.002
    n_shade: int = 61
    progress: bool = True
    plot: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()  # the stability options
        check_ints(self, 1, "steps", "n_records")
        check_ints(self, 2, "n_runs", "n_shade")
        check_ints(self, 0, "seed")
        if not self.starts or any(len(s) != 2 for s in self.starts):
            raise ValueError(f"starts: must be a non-empty list of [θ1, θ2], got {self.starts!r}")
        for i, s in enumerate(self.starts):
            for j, v in enumerate(s):
                check_in_range(f"starts[{i}][{j}]", v, -20.0, 20.0)
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_in_range("beta", self.beta, 0.0, 1.0)
        for name in ("alpha_theta", "alpha_w", "alpha_v"):
            check_positive(name, getattr(self, name))
        check_positive("alpha_b", self.alpha_b, allow_zero=True)


def _grid(steps: int, n_records: int) -> list[int]:
    """Linear grid ``0, ..., steps`` of at most ``n_records + 1`` points."""
    return sorted({round(k * steps / n_records) for k in range(n_records + 1)})


def _train(cfg: Fig310Config, algo: str, grid: list[int]) -> dict[str, torch.Tensor]:
    mdp = three_state()
    n = len(cfg.starts) * cfg.n_runs
    theta0 = torch.tensor(cfg.starts, dtype=torch.float64).repeat_interleave(cfg.n_runs, 0)
    policy = SigmoidPolicy(2, population_shape=(n,), theta0=theta0)
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[n], seed=cfg.seed + 1)
    torch.manual_seed(cfg.seed)
    kw = dict(
        gamma=cfg.gamma,
        lam_w=0.0,
        beta=cfg.beta,
        alpha_w=cfg.alpha_w,
        alpha_v=cfg.alpha_v,
        max_gain=cfg.max_gain,
        max_fisher_norm=cfg.max_fisher_norm,
    )
    if algo == "extended_ntd":
        kw.update(alpha_b=cfg.alpha_b, lam_b=0.0)
    loss = build_loss(algo, policy, **kw)  # ALGOS are the registry's names
    res = train_population(
        loss, policy, env, mdp, cfg.alpha_theta, grid, cfg.progress, algo, buffers=("w",)
    )
    k = len(grid)
    res["theta"] = res["theta"].reshape(k, len(cfg.starts), cfg.n_runs, 2)
    res["w"] = res["w"].reshape(k, len(cfg.starts), cfg.n_runs, 2)
    res["average_reward"] = res["average_reward"].reshape(k, len(cfg.starts), cfg.n_runs)
    return res


@driver(lambda cfg: 1)  # tiny tensors: intra-op threads only add synchronization
def run(cfg: Fig310Config, out_dir: Path) -> dict:
    """Write ``fig3_10.png``, ``fig3_10.csv`` (per algorithm, start and grid step: mean θ, mean
    and across-run variance of ŵ, mean R) and ``summary.json``; return the summary."""
    grid = _grid(cfg.steps, cfg.n_records)
    half = torch.tensor(grid) >= cfg.steps / 2
    results, summary = (
        {},
        {
            "steps": cfg.steps,
            "n_runs": cfg.n_runs,
            "starts": cfg.starts,
            "npg_variance": {},
            "npg_variance_per_start": {},
            "final_mean_reward": {},
            "final_mean_reward_per_start": {},
            "wall_time_s": {},
        },
    )
    rows = []
    for algo in ALGOS:
        t0 = time.perf_counter()
        res = _train(cfg, algo, grid)
        summary["wall_time_s"][algo] = round(time.perf_counter() - t0, 2)
        summary.setdefault("diverged", {})[algo] = int(res["diverged"].sum())
        results[algo] = res
        var = res["w"].var(2).sum(-1)  # [K, n_starts]
        per_start = var[half].mean(0)
        summary["npg_variance"][algo] = per_start.mean().item()
        summary["npg_variance_per_start"][algo] = per_start.tolist()
        r = res["average_reward"]
        summary["final_mean_reward"][algo] = r[-1].mean().item()
        summary["final_mean_reward_per_start"][algo] = r[-1].mean(-1).tolist()
        th, w = res["theta"].mean(2), res["w"].mean(2)
        for k, step in enumerate(grid):
            for s in range(len(cfg.starts)):
                rows.append(
                    [
                        algo, s, step, f"{th[k, s, 0]:.6f}", f"{th[k, s, 1]:.6f}",
                        f"{w[k, s, 0]:.6f}", f"{w[k, s, 1]:.6f}", f"{var[k, s]:.6e}",
                        f"{r[k, s].mean():.6f}",
                    ]
                )  # fmt: skip
    summary["variance_ratio_extended_over_ntd"] = (
        summary["npg_variance"]["extended_ntd"] / summary["npg_variance"]["ntd"]
    )
    header = ["algo", "start", "step", "theta1_mean", "theta2_mean", "w1_mean", "w2_mean"]
    write_csv(out_dir / "fig3_10.csv", [*header, "w_var_total", "R_mean"], rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, results, summary, out_dir / "fig3_10.png")
    return summary


def _plot(cfg: Fig310Config, results: dict, summary: dict, path: Path) -> None:
    plt = pyplot()

    th_all = torch.cat([results[a]["theta"].reshape(-1, 2) for a in ALGOS])
    lo = th_all.min(0).values - 0.5
    hi = th_all.max(0).values + 0.5
    a1 = torch.linspace(float(lo[0]), float(hi[0]), cfg.n_shade, dtype=torch.float64)
    a2 = torch.linspace(float(lo[1]), float(hi[1]), cfg.n_shade, dtype=torch.float64)
    t1, t2 = torch.meshgrid(a1, a2, indexing="xy")
    grid = torch.stack([t1.reshape(-1), t2.reshape(-1)], -1)
    mdp = three_state()
    pol = SigmoidPolicy(2, population_shape=(grid.shape[0],), theta0=grid)
    with torch.no_grad():
        shade = average_reward(mdp.P, mdp.R, pol.table(mdp.features)[0])
    shade = shade.reshape(cfg.n_shade, cfg.n_shade).numpy()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), sharex=True, sharey=True)
    titles = {"extended_ntd": "(a) extended NTD", "ntd": "(b) NTD"}
    extent = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    for ax, algo in zip(axes, ALGOS, strict=True):
        im = ax.imshow(shade, origin="lower", extent=extent, cmap="gray", aspect="auto")
        th = results[algo]["theta"]
        for s in range(th.shape[1]):
            for j in range(th.shape[2]):
                ax.plot(th[:, s, j, 0], th[:, s, j, 1], color=f"C{s}", lw=0.6, alpha=0.6)
            ax.plot([cfg.starts[s][0]], [cfg.starts[s][1]], "*", color=f"C{s}", ms=10)
        var = summary["npg_variance"][algo]
        ax.set_title(f"{titles[algo]}: mean Var[ŵ] (2nd half) = {var:.3g}")
        ax.set_xlabel(r"$\theta_1$")
        ax.set_ylabel(r"$\theta_2$")
    fig.colorbar(im, ax=axes.tolist(), label=r"$R(\theta)$", shrink=0.85)
    save_figure(fig, path)
