"""Figures 4.4/4.5: policy optimization on the fig 4.2 MDP over a learning-rate sweep.

Thesis ch. 4.4.2: on the 3-state MDP of fig 4.2 (:func:`~torchrl_nsg.envs.gamma_trap_three_state`:
c ~ U[0.95, 1), q_i ~ U[0.95, 1], θ_i ~ N(0, 0.5²), Gaussian 3×3 features, max_θ R(θ) = 1) the
learners LSLSD(0)-PG:b(s, s+1), LSLSD(0)-PG:b*(s, s+1), GPOMDP:V(s) and Konda's
Actor-Critic:V(s) (both with an LSTD(0) state-value baseline) optimize θ online with forgetting
β = 0.99, after a pre-learning period of 50 time steps with α = 0, over 1000 independent runs per
learning rate. Fig 4.4 shows the average reward reached against α; fig 4.5 the time courses at the
thesis's chosen rates (α = .16 for b, .08 for b*, .08 for Actor-Critic:V, .007 for GPOMDP:V).

**Populations.** Each (algorithm, α) is one population of ``n_runs`` learners (leading batch dim
``[N]``): learner i has its own MDP draw i, its own θ0 and its own chain (one
:class:`~torchrl_nsg.envs.FiniteMDPEnv` with batch ``[N]`` and one MDP per chain). The MDP draws
and θ0 are the same for every (algorithm, α) (common random numbers); the chains differ. With
``slice_len = 1`` (default, the thesis's per-step update) each population runs on the per-step
runner :func:`torchrl_nsg.training.run_online` (through
:func:`~torchrl_nsg.populations.run_population`: θ := θ + α·direction after every
transition, no TensorDict, no autograd). ``slice_len = T > 1`` keeps the TorchRL path it was
written for: :func:`torchrl_nsg.training.train_online` on env slices ``[N, T]`` with
``torch.optim.SGD(lr=α)``, the policy held fixed within a slice. Both paths draw the actions
from torch's global RNG (seeded per population) and the chains from the env's own generator, so
at T = 1 they give the same numbers to rounding.

**Readings taken** (the thesis does not print them; all are config fields):

* Horizon: not given in the text or the captions (the figures' axes are not legible in the text
  copy); default ``steps = 2000`` updates after pre-learning, at which the best learners have
  converged. The α grid is likewise not legible: a log grid that contains the four rates the
  thesis names for fig 4.5 (.007, .08, .16), ``(0.001, 0.003, 0.007, 0.02, 0.04, 0.08, 0.16,
  0.32)``.
* Discount of the comparators: not given; ``gamma = 0.99`` for GPOMDP's trace (= its value
  critic's γ) and Konda's critic; it meets the trap condition of docs/design.md, *Gamma-trap
  MDP*, for 85% of the c draws.
* Forgetting β = 0.99 is applied to every algorithm's sufficient statistics (LSLSD's A, B, c, n
  and baseline X, y; GPOMDP's running mean; Konda's A, b, F̂, n); λ = 0 everywhere.
* The average reward recorded is the exact R(θ_t) of each learner's own MDP
  (:func:`torchrl_nsg.exact.average_reward`), on a grid of ``n_records`` + 1 update counts
  (0 = the end of pre-learning, before the first update); "final" means after the last update.
* ``lslsd_none`` (eq 4.15 without baseline) is available but not in the default list: its
  variance on this MDP (|r| up to ~100 while R ≤ 1) makes it useless at any α, as the LSLSD-PG
  tests show.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg import populations
from torchrl_nsg._validation import check_in_range, check_ints, check_list, check_positive
from torchrl_nsg.envs import FiniteMDPEnv, gamma_trap_three_state
from torchrl_nsg.envs.generators import FiniteMDP
from torchrl_nsg.experiments import _common
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.training import threads

__all__ = ["ALGORITHMS", "Fig44Config", "make_loss", "run", "run_population"]

#: algorithm key -> legend of the thesis
ALGORITHMS = {
    "lslsd_b": "LSLSD-PG:b(s,s+1)",
    "lslsd_b_star": "LSLSD-PG:b*(s,s+1)",
    "gpomdp_v": "GPOMDP:V(s)",
    "konda_v": "Actor-Critic:V(s)",
    "lslsd_none": "LSLSD-PG (no baseline)",
}

#: the learning rates the thesis picks for fig 4.5
THESIS_ALPHA = {"lslsd_b": 0.16, "lslsd_b_star": 0.08, "konda_v": 0.08, "gpomdp_v": 0.007}


@dataclass
class Fig44Config:
    """Population size, horizon, α grid, algorithms and the estimator constants of ch. 4.4.2."""

    n_runs: int = 1000
    steps: int = 2000
    pre_steps: int = 50
    slice_len: int = 1
    alphas: list[float] = field(
        default_factory=lambda: [0.001, 0.003, 0.007, 0.02, 0.04, 0.08, 0.16, 0.32]
    )
    algorithms: list[str] = field(
        default_factory=lambda: ["lslsd_b", "lslsd_b_star", "gpomdp_v", "konda_v"]
    )
    beta: float = 0.99
    gamma: float = 0.99
    n_records: int = 40
    seed: int = 0
    #: torch intra-op threads during the run (restored after): the tensors are tiny ([1000, 3]),
    #: and on a shared machine a multi-threaded pool makes each kernel ~1000x slower.
    threads: int = 1
    progress: bool = True
    plot: bool = True

    def __post_init__(self) -> None:
        check_ints(self, 1, "n_runs", "steps", "slice_len", "n_records", "threads")
        check_ints(self, 0, "pre_steps", "seed")
        check_list("alphas", self.alphas, item=check_positive)
        check_list("algorithms", self.algorithms, among=ALGORITHMS, distinct=True)
        check_in_range("beta", self.beta, 0.0, 1.0, low_inclusive=False)
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)


def make_mdps(cfg: Fig44Config) -> FiniteMDP:
    """The ``n_runs`` MDP draws of fig 4.2 (batch ``[N]``: P, R ``[N, 3, 2, 3]``, features
    ``[N, 3, 3]``, θ0 ``[N, 3]``), from ``cfg.seed``."""
    return gamma_trap_three_state(
        batch_shape=(cfg.n_runs,), generator=torch.Generator().manual_seed(cfg.seed)
    )


def make_loss(name: str, policy: SigmoidPolicy, cfg: Fig44Config) -> torch.nn.Module:
    """The loss of algorithm ``name`` (a key of :data:`ALGORITHMS`) for ``policy`` ``[N]``
    (:func:`~torchrl_nsg.experiments._common.chapter4_loss` with ``cfg.gamma``, ``cfg.beta``)."""
    if name not in ALGORITHMS:
        raise ValueError(f"algorithms: unknown algorithm {name!r}")
    return _common.chapter4_loss(name, policy, cfg.gamma, cfg.beta)


def run_population(
    name: str, alpha: float, cfg: Fig44Config, mdp: FiniteMDP, seed: int
) -> dict[str, torch.Tensor]:
    """One population of ``N`` learners of algorithm ``name`` at rate α: pre-learning
    (``cfg.pre_steps`` env steps with α = 0, same estimator updates), then ``cfg.steps`` updates
    at rate α (per step on :func:`~torchrl_nsg.training.run_online` for ``slice_len = 1``,
    ``SGD(lr=α)`` on slices otherwise). Returns ``step`` ``[K]`` (env steps since pre-learning:
    updates × T), ``average_reward`` ``[K, N]`` (exact R(θ_t); the last row is after the final
    update) and ``diverged`` ``[N]``."""
    with threads(cfg.threads):
        torch.manual_seed(seed)
        policy = SigmoidPolicy(3, population_shape=(cfg.n_runs,), theta0=mdp.theta0)
        env = FiniteMDPEnv.from_mdp(mdp, seed=seed, validate=False)
        return populations.run_population(
            make_loss(name, policy, cfg),
            policy,
            env,
            mdp,
            alpha,
            updates=cfg.steps,
            every=max(1, cfg.steps // cfg.n_records),
            slice_len=cfg.slice_len,
            pre_steps=cfg.pre_steps,
            progress=cfg.progress,
            desc=f"{name} a={alpha:g}",
        )


@driver(lambda cfg: cfg.threads)
def run(cfg: Fig44Config, out_dir: Path) -> dict:
    """Run every (algorithm, α) population; write ``fig4_4.png`` (final R vs α, fig 4.4),
    ``fig4_5.png`` (R vs steps per α, one panel per algorithm, fig 4.5), ``fig4_4.csv`` (per
    algorithm, α and recorded step: mean and std of R over the learners) and ``summary.json``
    (final mean R per algorithm and α, best α per algorithm); return the summary."""
    mdp = make_mdps(cfg)
    curves: dict[str, dict[float, dict[str, torch.Tensor]]] = {}
    t0 = time.perf_counter()
    rows = []
    for k, name in enumerate(cfg.algorithms):
        curves[name] = {}
        for j, alpha in enumerate(cfg.alphas):
            res = run_population(name, alpha, cfg, mdp, seed=cfg.seed + 1 + 1000 * k + j)
            curves[name][alpha] = res
            r = res["average_reward"]
            ok = ~res["diverged"]
            for i, s in enumerate(res["step"].tolist()):
                ri = r[i, ok]
                rows.append(
                    [name, f"{alpha:g}", s, f"{ri.mean():.6f}", f"{ri.std():.6f}", int((~ok).sum())]
                )
    wall = time.perf_counter() - t0
    header = ["algorithm", "alpha", "step", "mean_R", "std_R", "n_diverged"]
    write_csv(out_dir / "fig4_4.csv", header, rows)
    summary: dict = {
        "n_runs": cfg.n_runs,
        "steps": cfg.steps,
        "slice_len": cfg.slice_len,
        "initial_mean_R": None,
        "final_mean_R": {},
        "final_std_R": {},
        "n_diverged": {},
        "best_alpha": {},
        "best_final_mean_R": {},
        "wall_time_s": round(wall, 1),
    }
    for name, per_alpha in curves.items():
        fin = {}
        for alpha, res in per_alpha.items():
            ok = ~res["diverged"]
            fin[alpha] = res["average_reward"][-1, ok].mean().item() if ok.any() else float("nan")
            summary["final_std_R"].setdefault(name, {})[f"{alpha:g}"] = (
                res["average_reward"][-1, ok].std().item()
            )
            summary["n_diverged"].setdefault(name, {})[f"{alpha:g}"] = int((~ok).sum())
            if summary["initial_mean_R"] is None:
                summary["initial_mean_R"] = res["average_reward"][0].mean().item()
        summary["final_mean_R"][name] = {f"{a:g}": v for a, v in fin.items()}
        finite = {a: v for a, v in fin.items() if math.isfinite(v)}
        best = max(finite, key=finite.get) if finite else None
        summary["best_alpha"][name] = best
        summary["best_final_mean_R"][name] = finite.get(best) if best is not None else None
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, curves, out_dir)
    return summary


def _plot(cfg: Fig44Config, curves: dict, out_dir: Path) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, per_alpha in curves.items():
        alphas = sorted(per_alpha)
        mean = [
            per_alpha[a]["average_reward"][-1][~per_alpha[a]["diverged"]].mean() for a in alphas
        ]
        ax.plot(alphas, mean, "o-", label=ALGORITHMS[name])
    ax.set_xscale("log")
    ax.set_xlabel(r"learning rate $\alpha$")
    ax.set_ylabel(rf"mean $R(\theta)$ after {cfg.steps} steps")
    ax.set_title(f"fig 4.4: {cfg.n_runs} runs per point")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out_dir / "fig4_4.png")

    n = len(curves)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.8), squeeze=False, sharey=True)
    cmap = plt.get_cmap("viridis")
    for ax, (name, per_alpha) in zip(axes[0], curves.items(), strict=True):
        alphas = sorted(per_alpha)
        for i, a in enumerate(alphas):
            res = per_alpha[a]
            r = res["average_reward"][:, ~res["diverged"]]
            ax.plot(
                res["step"],
                r.mean(-1),
                color=cmap(i / max(len(alphas) - 1, 1)),
                lw=2.2 if THESIS_ALPHA.get(name) == a else 1.0,
                label=rf"$\alpha$={a:g}",
            )
        ax.set_title(ALGORITHMS[name])
        ax.set_xlabel("time step (after pre-learning)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(r"mean average reward $R(\theta_t)$")
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out_dir / "fig4_5.png")
