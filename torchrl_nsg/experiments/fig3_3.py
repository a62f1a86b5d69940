"""Figure 3.3: NTD at several forgetting rates β against Kimura's actor-critic, two-state MDP.

Thesis ch. 3.2.5, "Performance of NTD algorithm at various β": on Kakade's two-state MDP
(:func:`~torchrl_nsg.envs.generators.kakade_two_state`, one-hot features, π(self|s) = σ(θ_s),
θ0 = [1.4, −2.2], d(θ0) ≈ (0.82, 0.18)) NTD (:class:`~torchrl_nsg.objectives.NTDLoss`, gradient
estimator, λ_w = 0, ι = 0) runs at β ∈ {0, .99, .995, .999, .9995, 1} and Kimura's actor-critic
(:class:`~torchrl_nsg.objectives.KimuraACLoss`) at λ ∈ {0, .5, .9, .99, .999}, each the average of
ten independent runs. Panel (a): average reward over time; panel (b): θ phase plane. The thesis's
claim: NTD with β near 1 (a natural gradient) leaves the plateau, lower β (closer to the ordinary
gradient) and Kimura's method stay on it.

**Meta-parameters** (Table 3.2, read from the thesis text, which is legible): γ = .9, α_w = .1,
α_v = .05, λ_w = 0, λ_v = 0 for every run; α_θ = .3, .0015, 7.5e-4, 1.5e-4, 7.5e-5, 4.5e-5 for
β = 0, .99, .995, .999, .9995, 1; Kimura's AC α_θ = .03, .015, .005, .004, .003 for
λ = 0, .5, .9, .99, .999 (α_v = .05, λ_v = 0); the table's "λ" column: docs/design.md, *Lambda
columns*.

**Horizon.** The thesis text gives no horizon for fig 3.3; the default 10⁶ steps is a reading
(the exact natural-gradient flow with β = 1's α_θ reaches R > 1.9 after ~5.6·10⁴ steps, so the
plot covers the NTD successes with a margin and shows whether the others leave the plateau in
20× that time).

**Protocol.** Per-step updates through :func:`torchrl_nsg.training.run_online`
(θ := θ + α_θ·direction after every transition; the same numbers as T = 1 Collector slices with
SGD). All NTD settings are one population, and all AC settings
another: policy ``theta [settings · n_runs, 2]``, an env batch of the same size (one chain per
run), critics per run, β (or λ) and α_θ given per learner (the losses accept per-learner
hyper-parameters, and so does the runner's α_θ). So the thesis scale
(10⁶ steps for 6 + 5 settings) costs two populations' time, not eleven. Every
setting uses the same seeds (env generator ``seed + 1``, actions ``torch.manual_seed(seed)``).
R(θ_t) is computed exactly (:func:`torchrl_nsg.exact.average_reward`) with θ on a geometric step
grid of ``n_records`` points. A learner whose direction is not finite, or with some
|θ_i| > 10³ at a grid point, is stopped there and counted in ``diverged`` (the others go on).
"Steps to R > 1.9" is the first grid step at which the ten-run mean R exceeds 1.9 (resolution:
the grid), ``None`` when it never does (the setting stays on the plateau); per-run crossing steps
are reported too.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import torch

from torchrl_nsg._validation import (
    check_in_range,
    check_ints,
    check_positive,
)
from torchrl_nsg.config import StabilityConfig
from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import kakade_two_state
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives import build_loss
from torchrl_nsg.populations import (
    first_crossing,
    per_setting,
    record_grid,
    split_settings,
    train_population,
)

__all__ = ["Fig33Config", "run"]

#: Table 3.2: α_θ of NTD per β and of Kimura's AC per λ.
NTD_ALPHA_THETA = {
    0.0: 0.3,
    0.99: 0.0015,
    0.995: 7.5e-4,
    0.999: 1.5e-4,
    0.9995: 7.5e-5,
    1.0: 4.5e-5,
}
AC_ALPHA_THETA = {0.0: 0.03, 0.5: 0.015, 0.9: 0.005, 0.99: 0.004, 0.999: 0.003}


@dataclass
class Fig33Config(StabilityConfig):
    """Horizon, population and Table 3.2's meta-parameters (see the module docstring)."""

    steps: int = 1_000_000
    n_runs: int = 10
    n_records: int = 200
    seed: int = 0
    gamma: float = 0.9
    alpha_w: float = 0.1
    alpha_v: float = 0.05
    threshold: float = 1.9
    betas: list[float] = field(default_factory=lambda: list(NTD_ALPHA_THETA))
    ntd_alpha_theta: list[float] = field(default_factory=lambda: list(NTD_ALPHA_THETA.values()))
    lams: list[float] = field(default_factory=lambda: list(AC_ALPHA_THETA))
    ac_alpha_theta: list[float] = field(default_factory=lambda: list(AC_ALPHA_THETA.values()))
    #: run each population as compiled chunks (``run_online(compile=True)``; module docstring)
    compile: bool = False
    progress: bool = True
    plot: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()  # the stability options
        if not isinstance(self.compile, bool):
            raise ValueError(f"compile: expected a bool, got {self.compile!r}")
        check_ints(self, 1, "steps", "n_runs", "n_records")
        check_ints(self, 0, "seed")
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_positive("alpha_w", self.alpha_w)
        check_positive("alpha_v", self.alpha_v)
        check_in_range("threshold", self.threshold, 0.0, 2.0)
        for values, rates, vname, rname in (
            (self.betas, self.ntd_alpha_theta, "betas", "ntd_alpha_theta"),
            (self.lams, self.ac_alpha_theta, "lams", "ac_alpha_theta"),
        ):
            if len(values) != len(rates):
                raise ValueError(
                    f"{rname}: needs one α_θ per entry of {vname} ({len(values)}), got {len(rates)}"
                )
            for i, v in enumerate(values):  # an empty list: that algorithm is not run
                check_in_range(f"{vname}[{i}]", v, 0.0, 1.0)
            for i, a in enumerate(rates):
                check_positive(f"{rname}[{i}]", a)


def _setting(
    cfg: Fig33Config,
    algo: str,
    value: float | list[float],
    alpha_theta: float | list[float],
    grid: list[int],
) -> dict[str, torch.Tensor]:
    """A population of ``n_runs`` learners per value of ``algo``'s parameter ("ntd": β;
    "ac": λ), with the matching α_θ: learner ``g · n_runs + i`` is run i of setting g. Records
    are ``[K, settings · n_runs, ...]``."""
    values = value if isinstance(value, list) else [value]
    alphas = alpha_theta if isinstance(alpha_theta, list) else [alpha_theta]
    N = cfg.n_runs * len(values)
    mdp = kakade_two_state()
    policy = SigmoidPolicy(2, population_shape=(N,), theta0=mdp.theta0)
    env = FiniteMDPEnv.from_mdp(mdp, batch_size=[N], seed=cfg.seed + 1)
    torch.manual_seed(cfg.seed)
    per_learner = partial(per_setting, runs=cfg.n_runs)
    if algo == "ntd":
        name, own = "ntd", dict(lam_w=0.0, beta=per_learner(values), alpha_w=cfg.alpha_w)
        desc = f"NTD beta={values}"
    else:
        name, own = "kimura_ac", dict(lam=per_learner(values))
        desc = f"AC lambda={values}"
    loss = build_loss(
        name,
        policy,
        gamma=cfg.gamma,
        alpha_v=cfg.alpha_v,
        lam_v=0.0,
        max_gain=cfg.max_gain,
        max_fisher_norm=cfg.max_fisher_norm,
        **own,
    )
    return train_population(
        loss, policy, env, mdp, per_learner(alphas), grid, cfg.progress, desc, compile=cfg.compile
    )


@driver(lambda cfg: 1)  # [10, 2] tensors: intra-op threads only add synchronization
def run(cfg: Fig33Config, out_dir: Path) -> dict:
    """Write ``fig3_3.png``, ``fig3_3.csv`` (per setting and grid step: mean/min/max R over the
    runs, mean θ) and ``summary.json``; return the summary."""
    grid = record_grid(cfg.steps, cfg.n_records)
    settings = [("ntd", b, a) for b, a in zip(cfg.betas, cfg.ntd_alpha_theta, strict=True)]
    settings += [("ac", lam, a) for lam, a in zip(cfg.lams, cfg.ac_alpha_theta, strict=True)]
    results: dict[tuple[str, float], dict[str, torch.Tensor]] = {}
    summary: dict = {
        "steps": cfg.steps,
        "n_runs": cfg.n_runs,
        "threshold": cfg.threshold,
        "steps_to_threshold": {"ntd_beta": {}, "ac_lambda": {}},
        "runs_reaching_threshold": {"ntd_beta": {}, "ac_lambda": {}},
        "per_run_steps_to_threshold": {"ntd_beta": {}, "ac_lambda": {}},
        "final_mean_reward": {"ntd_beta": {}, "ac_lambda": {}},
        "on_plateau": {"ntd_beta": [], "ac_lambda": []},
        "diverged": {"ntd_beta": {}, "ac_lambda": {}},
        "wall_time_s": {},
    }
    rows = []
    populations: dict[tuple[str, float], tuple[dict[str, torch.Tensor], float]] = {}
    for algo in ("ntd", "ac"):
        group = [(v, a) for al, v, a in settings if al == algo]
        if not group:
            continue
        t0 = time.perf_counter()
        res = _setting(cfg, algo, [v for v, _ in group], [a for _, a in group], grid)
        wall = time.perf_counter() - t0
        for (v, _), part in zip(group, split_settings(res, cfg.n_runs), strict=True):
            populations[algo, v] = (part, wall)
    for algo, value, alpha in settings:
        res, wall = populations[algo, value]
        results[algo, value] = res
        group = "ntd_beta" if algo == "ntd" else "ac_lambda"
        key = f"{value:g}"
        steps, r = res["step"], res["average_reward"]
        mean_r = r.mean(-1)
        cross = first_crossing(steps, mean_r, cfg.threshold)
        per_run = [first_crossing(steps, r[:, i], cfg.threshold) for i in range(r.shape[1])]
        summary["steps_to_threshold"][group][key] = cross
        summary["per_run_steps_to_threshold"][group][key] = per_run
        summary["runs_reaching_threshold"][group][key] = sum(p is not None for p in per_run)
        summary["final_mean_reward"][group][key] = mean_r[-1].item()
        summary["diverged"][group][key] = int(res["diverged"].sum())
        if cross is None:
            summary["on_plateau"][group].append(value)
        summary["wall_time_s"][f"{algo}_population"] = round(wall, 2)
        theta = res["theta"].mean(1)
        for k in range(steps.numel()):
            stats = (mean_r[k], r[k].min(), r[k].max(), theta[k, 0], theta[k, 1])
            rows.append([algo, key, f"{alpha:g}", int(steps[k]), *(f"{x:.6f}" for x in stats)])
    header = ["algo", "param", "alpha_theta", "step", "R_mean", "R_min", "R_max"]
    write_csv(out_dir / "fig3_3.csv", [*header, "theta1_mean", "theta2_mean"], rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, results, out_dir / "fig3_3.png")
    return summary


def _plot(cfg: Fig33Config, results: dict, path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(2, 2, figsize=(11, 9.5))
    titles = {"ntd": r"NTD, $\beta$", "ac": r"Kimura AC, $\lambda$"}
    for col, algo in enumerate(("ntd", "ac")):
        ax_r, ax_p = axes[0, col], axes[1, col]
        keys = [k for k in results if k[0] == algo]
        if not keys:
            for ax in (ax_r, ax_p):
                ax.text(0.5, 0.5, f"{titles[algo]}: not run", ha="center", transform=ax.transAxes)
                ax.set_axis_off()
            continue
        cmap = plt.get_cmap("viridis", max(len(keys), 2))
        for i, k in enumerate(keys):
            res = results[k]
            steps = res["step"].clamp_min(1).numpy()
            label = f"{k[1]:g}"
            ax_r.plot(steps, res["average_reward"].mean(-1).numpy(), color=cmap(i), label=label)
            th = res["theta"]
            for j in range(th.shape[1]):
                ax_p.plot(th[:, j, 0], th[:, j, 1], color=cmap(i), lw=0.5, alpha=0.35)
            ax_p.plot(th.mean(1)[:, 0], th.mean(1)[:, 1], color=cmap(i), lw=1.8, label=label)
        ax_r.axhline(cfg.threshold, color="gray", ls=":", lw=0.8)
        ax_r.set_xscale("log")
        ax_r.set_xlabel("time steps")
        ax_r.set_ylabel(r"average reward $R(\theta)$")
        ax_r.set_title(f"(a) {titles[algo]} (mean of {cfg.n_runs} runs)")
        ax_r.legend(title=titles[algo], fontsize=8)
        ax_p.plot([1.4], [-2.2], "k*", ms=10)
        ax_p.set_xlabel(r"$\theta_1$")
        ax_p.set_ylabel(r"$\theta_2$")
        ax_p.set_title(f"(b) phase plane, {titles[algo]}")
        ax_p.legend(title=titles[algo], fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
