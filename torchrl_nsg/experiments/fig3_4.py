"""Figures 3.4/3.5: NTD against NAC on Kakade's two-state MDP with redundant state features.

Thesis ch. 3.2.5 ("Comparison with NAC algorithm"): the two-state MDP of fig 3.2
(:func:`~torchrl_nsg.envs.kakade_two_state`; action 0 = self, 1 = cross; self at s₁ pays 1, self
at s₂ pays 2) observed through n-dimensional features φ(s₁), φ(s₂) ∈ Rⁿ, n ∈ {2, 5, 15, 50, 100},
whose elements are drawn from U[0, 1] and then normalized to unit length, once per run. The policy
is π(self|s) = σ(θᵀφ(s)), θ ∈ Rⁿ. Meta-parameters (Table 3.3): NTD γ = .9, β = 1, α_θ = .0003,
α_w = .5, α_v = .2, λ = λ_v = 0 (:class:`~torchrl_nsg.objectives.NTDLoss`, TD(0) value critic on
φ); NAC γ = .9, β = .999, α_θ = .001, λ = 0, ε = π/180
(:class:`~torchrl_nsg.objectives.NACLoss`: LSTD-Q on [ψ; φ], minimum-norm pseudo-inverse with the
relative singular-value cutoff 1e-10, an update candidate every step, Peters' angle criterion).
Both learners update per step (T = 1), as in the thesis, on the per-step runner
:func:`~torchrl_nsg.training.run_online` (the whole population stops once every run has
succeeded: the ``on_step`` hook raises :class:`~torchrl_nsg.training.StopRun`).

**NAC's solve** (``nac_basis``). The thesis's NAC solves the 2n×2n LSTD-Q system at every step
(an SVD of a 200×200 matrix per step and run at n = 100, ~11 h for the figure on one core).
Every joint feature [ψ(s, a); φ(s)] of this task lies in the 4-dim span of
Q = blockdiag(orth{φ(s₁), φ(s₂)}, orth{φ(s₁), φ(s₂)}), so with ``nac_basis = true`` (the
default) each run's NAC keeps its statistics in those coordinates (``NACLoss(basis=Q)``,
:func:`~torchrl_nsg.objectives.nac.sigmoid_joint_basis`): the same minimum-norm estimate as the
full solve with the 1e-10 cutoff, without the rounding noise the cutoff removes (the two agree
to ~1e-13 relative, ``tests/test_nac_subspace.py``; with β = .999 that noise stays below the
cutoff over the 50 000 steps: 5th singular value 6.6e-15·σ_max after 5000 steps, 7.8e-15 after
20 000 at n = 100). Fig 3.5's *computational time* is the thesis algorithm's all the same: a
population of the full NAC on the same features runs ``nac_full_timing_steps`` steps (default
300) from θ0, and its amortized per-step cost is the NAC row's ``thesis_wall_per_run_step_s``,
used for ``median_time_to_success_s`` and the NAC/NTD wall-time ratio (the subspace solve's own
cost is reported beside it).

Figure 3.4 is the success rate per n; figure 3.5 (a) the computational time and (b) the time
steps to success, over the successful runs only.

**Readings taken** (docs/design.md, *Success criterion with redundant features*): a run
succeeds at the first step t ≤ ``max_steps`` after whose actor update the log-odds
θᵀφ(s₁) < ``s1_below`` (0: leave s₁, index 0, the reward-1 self-loop) and θᵀφ(s₂) >
``s2_above`` (5: stay in s₂, the reward-2 self-loop), from the minimum-norm θ0 with
θᵀφ(sᵢ) = (1.4, −2.2) (:func:`~torchrl_nsg.envs.generators.redundant_theta0`, the plateau
policy of fig 3.2). Further:

- "Computational time" per run: the runs of one (algorithm, n) are one population, so a single
  run's time is not measured on its own. The wall time ``wall_s`` of the whole population loop
  (it stops when every run has succeeded or at ``max_steps``) gives the amortized per-run cost
  ``wall_per_run_step_s = wall_s / (steps run · N)``; the time to success of a run is its step
  count times that cost. NTD and NAC of one n are timed in the same process, one after the
  other, on the same features and with the same seed. NAC's cost per step hardly depends on θ,
  so timing the full solve over its first steps stands for the whole run.
- ``wall_limit_s`` (not in the thesis) caps a population's wall time; such a row is marked
  ``truncated`` and its success rate and medians cover only the ``steps_run`` steps it ran
  (a lower bound on the success rate; medians over the runs that succeeded that early).

**Shapes.** Features ``[N, 2, n]``, θ ``[N, n]``, logits ``[N, 2]``; per (algorithm, n) the
first success step ``[N]`` (0: no success within ``max_steps``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._validation import (
    check_in_range,
    check_int,
    check_ints,
    check_list,
    check_positive,
)
from torchrl_nsg.config import StabilityConfig
from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import kakade_two_state
from torchrl_nsg.envs.generators import redundant_features as random_features
from torchrl_nsg.envs.generators import redundant_theta0 as initial_theta
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import build_loss
from torchrl_nsg.objectives.nac import sigmoid_joint_basis as nac_basis
from torchrl_nsg.populations import first_success

__all__ = ["ALGORITHMS", "Fig34Config", "run", "simulate", "success_mask"]

#: the figure's learners: its name -> the registry's (:mod:`torchrl_nsg.objectives.registry`)
ALGORITHMS = {"NTD": "ntd", "NAC": "nac"}


@dataclass
class Fig34Config(StabilityConfig):
    """Feature dimensions, population size, run length and Table 3.3's meta-parameters."""

    dims: list[int] = field(default_factory=lambda: [2, 5, 15, 50, 100])
    n_runs: int = 100
    max_steps: int = 50_000
    algorithms: list[str] = field(default_factory=lambda: list(ALGORITHMS))
    gamma: float = 0.9
    #: NTD (Table 3.3): β = 1, α_θ = .0003, α_w = .5, α_v = .2, λ = λ_v = 0.
    ntd_beta: float = 1.0
    ntd_alpha_theta: float = 0.0003
    ntd_alpha_w: float = 0.5
    ntd_alpha_v: float = 0.2
    #: NAC (Table 3.3): β = .999, α_θ = .001, λ = 0, ε = π/180 (``None``: no angle criterion).
    nac_beta: float = 0.999
    nac_alpha_theta: float = 0.001
    nac_angle: float | None = math.pi / 180
    nac_rcond: float = 1e-10
    #: NAC's solve in the 4-dim span of the joint features (module docstring, "NAC's solve");
    #: ``False``: the full 2n×2n SVD solve every step.
    nac_basis: bool = True
    #: steps of the full-solve NAC population timed per n (fig 3.5's computational time).
    nac_full_timing_steps: int = 300
    #: success thresholds: θᵀφ(s₁) < ``s1_below`` and θᵀφ(s₂) > ``s2_above``.
    s1_below: float = 0.0
    s2_above: float = 5.0
    #: stop a population early after this many seconds (``None``: never); its runs that have not
    #: succeeded by then count as failures within ``steps_run`` steps (see the summary).
    wall_limit_s: float | None = None
    seed: int = 0
    progress: bool = False
    plot: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()  # the stability options
        check_list("dims", self.dims, item=lambda n, v: check_int(n, v, 2))
        check_ints(self, 1, "n_runs", "max_steps", "nac_full_timing_steps")
        check_list("algorithms", self.algorithms, among=ALGORITHMS, distinct=True)
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_in_range("ntd_beta", self.ntd_beta, 0.0, 1.0)
        check_in_range("nac_beta", self.nac_beta, 0.0, 1.0)
        for name in ("ntd_alpha_theta", "ntd_alpha_w", "ntd_alpha_v", "nac_alpha_theta"):
            check_positive(name, getattr(self, name))
        if self.nac_angle is not None:
            check_in_range("nac_angle", self.nac_angle, 0.0, math.pi, low_inclusive=False)
        check_in_range(
            "nac_rcond", self.nac_rcond, 0.0, 1.0, low_inclusive=False, high_inclusive=False
        )
        if not isinstance(self.nac_basis, bool):
            raise ValueError(f"nac_basis: must be true or false, got {self.nac_basis!r}")
        check_in_range("s1_below", self.s1_below, -50.0, 50.0)
        check_in_range("s2_above", self.s2_above, -50.0, 50.0)
        if self.wall_limit_s is not None:
            check_positive("wall_limit_s", self.wall_limit_s)


def success_mask(logits: torch.Tensor, cfg: Fig34Config) -> torch.Tensor:
    """``logits[N, 2]`` = θᵀφ(s₁), θᵀφ(s₂) → ``[N]`` bool: θᵀφ(s₁) < 0 and θᵀφ(s₂) > 5."""
    return (logits[:, 0] < cfg.s1_below) & (logits[:, 1] > cfg.s2_above)


def _loss(
    algo: str, policy: SigmoidPolicy, cfg: Fig34Config, features: torch.Tensor
) -> tuple[torch.nn.Module, float]:
    """The loss of ``algo`` (Table 3.3's meta-parameters) and its α_θ."""
    if algo == "NTD":
        kwargs = dict(
            gamma=cfg.gamma,
            lam_w=0.0,
            beta=cfg.ntd_beta,
            alpha_w=cfg.ntd_alpha_w,
            lam_v=0.0,
            alpha_v=cfg.ntd_alpha_v,
            max_gain=cfg.max_gain,
        )
        lr = cfg.ntd_alpha_theta
    else:
        kwargs = dict(
            gamma=cfg.gamma,
            lam=0.0,
            beta=cfg.nac_beta,
            update_every=1,
            rcond=cfg.nac_rcond,
            angle=cfg.nac_angle,
            basis=nac_basis(features) if cfg.nac_basis else None,
        )
        lr = cfg.nac_alpha_theta
    loss = build_loss(ALGORITHMS[algo], policy, max_fisher_norm=cfg.max_fisher_norm, **kwargs)
    return loss, lr


def simulate(algo: str, features: torch.Tensor, cfg: Fig34Config, seed: int) -> dict:
    """Run the population ``features[N, 2, n]`` of ``algo`` for up to ``cfg.max_steps`` per-step
    updates on :func:`~torchrl_nsg.training.run_online` (stopping when every run has succeeded,
    or at ``cfg.wall_limit_s``); NAC solves in the span of :func:`nac_basis` when
    ``cfg.nac_basis``, else the full system. Actions are drawn with the global torch RNG seeded
    with ``seed`` (the draws of the TorchRL face), the chains with the env's own generator.

    Returns :func:`~torchrl_nsg.populations.first_success`'s ``first_success [N]``,
    ``steps_run``, ``wall_s``, ``diverged [N]``, and ``final_logits [N, 2]``."""
    torch.manual_seed(seed)
    N, _, n = features.shape
    mdp = kakade_two_state()
    policy = SigmoidPolicy(n, population_shape=(N,), theta0=initial_theta(features))
    loss, lr = _loss(algo, policy, cfg, features)
    env = FiniteMDPEnv(mdp.P, mdp.R, features, batch_size=[N], seed=seed, validate=False)
    out = first_success(
        env,
        loss,
        lr,
        lambda: success_mask(policy.logits(features), cfg),
        steps=cfg.max_steps,
        wall_limit_s=cfg.wall_limit_s,
        progress=cfg.progress,
        desc=f"{algo} n={n}",
    )
    with torch.no_grad():
        out["final_logits"] = policy.logits(features)
    return out


def _full_timing_config(cfg: Fig34Config) -> Fig34Config:
    """``cfg`` with NAC's full solve, run for ``nac_full_timing_steps`` steps at most."""
    return dataclasses.replace(
        cfg,
        nac_basis=False,
        max_steps=min(cfg.nac_full_timing_steps, cfg.max_steps),
        progress=False,
    )


def _median(x: torch.Tensor) -> float | None:
    return None if x.numel() == 0 else float(x.double().quantile(0.5))


@driver(lambda cfg: None)  # torch's threads
def run(cfg: Fig34Config, out_dir: Path) -> dict:
    """Write ``fig3_4.png`` (success rate, steps to success, time to success vs n),
    ``fig3_4.csv`` (one row per algorithm and n) and ``summary.json``; return the summary."""
    t_start = time.perf_counter()
    gen = torch.Generator().manual_seed(cfg.seed)
    rows: list[dict] = []
    per_n: dict[str, dict] = {}
    for k, n in enumerate(cfg.dims):
        features = random_features(cfg.n_runs, n, gen)
        entry: dict = {}
        for algo in cfg.algorithms:
            res = simulate(algo, features, cfg, seed=cfg.seed * 1000 + k)
            first = res["first_success"]
            ok = first > 0
            per_step = res["wall_s"] / (res["steps_run"] * cfg.n_runs)
            thesis_step, timing_steps = per_step, None
            if algo == "NAC" and cfg.nac_basis:  # time the thesis's full solve (docstring)
                timing = simulate(algo, features, _full_timing_config(cfg), cfg.seed * 1000 + k)
                timing_steps = timing["steps_run"]
                thesis_step = timing["wall_s"] / (timing_steps * cfg.n_runs)
            med = _median(first[ok])
            row = {
                "algorithm": algo,
                "n": n,
                "n_runs": cfg.n_runs,
                "success_rate": ok.double().mean().item(),
                "median_steps": med,
                "mean_steps": first[ok].double().mean().item() if ok.any() else None,
                "median_time_to_success_s": None if med is None else med * thesis_step,
                "wall_s": res["wall_s"],
                "steps_run": res["steps_run"],
                "truncated": res["steps_run"] < cfg.max_steps and not bool(ok.all()),
                "wall_per_run_step_s": per_step,
                "thesis_wall_per_run_step_s": thesis_step,
                "nac_solver": None if algo != "NAC" else ("subspace" if cfg.nac_basis else "full"),
                "full_timing_steps": timing_steps,
                "n_diverged": int(res["diverged"].sum()),
            }
            rows.append(row)
            entry[algo] = row
        if "NTD" in entry and "NAC" in entry:
            a, b = entry["NAC"], entry["NTD"]
            keys = ("median_steps", "median_time_to_success_s")
            ratio = {k: a[k] / b[k] if a[k] and b[k] else None for k in keys}
            entry["ratio_NAC_over_NTD"] = {
                # the thesis algorithm's (full-solve) cost; the run's own cost beside it
                "wall_per_step": a["thesis_wall_per_run_step_s"] / b["wall_per_run_step_s"],
                "wall_per_step_as_run": a["wall_per_run_step_s"] / b["wall_per_run_step_s"],
                "median_steps": ratio["median_steps"],
                "median_time_to_success": ratio["median_time_to_success_s"],
            }
        per_n[str(n)] = entry
    cols = list(rows[0])
    write_csv(out_dir / "fig3_4.csv", cols, [[r[c] for c in cols] for r in rows])
    total = sum(r["wall_s"] for r in rows)
    worst = sum(r["wall_per_run_step_s"] * cfg.n_runs * cfg.max_steps for r in rows)
    summary = {
        "config": {
            "dims": list(cfg.dims),
            "n_runs": cfg.n_runs,
            "max_steps": cfg.max_steps,
            "algorithms": list(cfg.algorithms),
            "seed": cfg.seed,
            "nac_basis": cfg.nac_basis,
            "nac_full_timing_steps": cfg.nac_full_timing_steps,
        },
        "success_criterion": (
            f"theta^T phi(s1) < {cfg.s1_below} and theta^T phi(s2) > {cfg.s2_above} "
            f"within {cfg.max_steps} steps (s1 = state index 0, reward-1 self-loop)"
        ),
        "per_n": per_n,
        "total_wall_s": total,
        #: wall time of the whole run() call, full-solve timings included
        "run_wall_s": time.perf_counter() - t_start,
        #: every population run for the full max_steps at the measured per-step cost
        "wall_s_if_all_ran_max_steps": worst,
    }
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, rows, out_dir / "fig3_4.png")
    return summary


def _plot(cfg: Fig34Config, rows: list[dict], path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    panels = [
        ("success_rate", "success rate (fig 3.4)", False),
        ("median_steps", "median time steps to success (fig 3.5b)", True),
        ("median_time_to_success_s", "median time to success [s] (fig 3.5a)", True),
    ]
    for ax, (key, title, logy) in zip(axes, panels, strict=True):
        for algo, marker in zip(cfg.algorithms, ("o", "s"), strict=False):
            pts = [(r["n"], r[key]) for r in rows if r["algorithm"] == algo and r[key] is not None]
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, marker=marker, label=algo)
                cut = [
                    (r["n"], r[key])
                    for r in rows
                    if r["algorithm"] == algo and r[key] is not None and r["truncated"]
                ]
                if cut:  # stopped by wall_limit_s: a lower bound on the success rate
                    cx, cy = zip(*cut, strict=True)
                    ax.plot(cx, cy, ls="", marker=marker, ms=11, mfc="none", color="k")
        ax.set_xscale("log")
        if logy:
            ax.set_yscale("log")
        ax.set_xticks(list(cfg.dims))
        ax.set_xticklabels([str(n) for n in cfg.dims])
        ax.set_xlabel("feature dimension n")
        ax.set_title(title)
        ax.legend()
    axes[0].set_ylim(-0.05, 1.05)
    cut = (
        " (circled: population stopped by wall_limit_s before max_steps)"
        if any(r["truncated"] for r in rows)
        else ""
    )
    fig.suptitle(
        f"Two-state MDP, {cfg.n_runs} runs per (algorithm, n), success within "
        f"{cfg.max_steps} steps{cut}"
    )
    fig.tight_layout()
    save_figure(fig, path)
