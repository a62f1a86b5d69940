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
λ = 0, .5, .9, .99, .999 (α_v = .05, λ_v = 0). The table's single "λ" column is read as λ_w for
NTD (all 0) and as the policy trace's λ for AC.

**Horizon.** The thesis text gives no horizon for fig 3.3; the default 10⁶ steps is a reading
(the exact natural-gradient flow with β = 1's α_θ reaches R > 1.9 after ~5.6·10⁴ steps, so the
plot covers the NTD successes with a margin and shows whether the others leave the plateau in
20× that time).

**Protocol.** Per-step updates (slices of T = 1) through :func:`torchrl_nsg.training.train_online`
with SGD (θ := θ + α_θ·direction). All NTD settings are one population, and all AC settings
another: policy ``theta [settings · n_runs, 2]``, an env batch of the same size (one chain per
run), critics per run, β (or λ) and α_θ given per learner (the losses accept per-learner
hyper-parameters; α_θ scales each learner's gradient with SGD at lr = 1). So the thesis scale
(10⁶ steps for 6 + 5 settings) costs two populations' time, not eleven. Every
setting uses the same seeds (env generator ``seed + 1``, actions ``torch.manual_seed(seed)``).
R(θ_t) is computed exactly (:func:`torchrl_nsg.exact.average_reward`) with θ on a geometric step
grid of ``n_records`` points. "Steps to R > 1.9" is the first grid step at which the ten-run mean
R exceeds 1.9 (resolution: the grid), ``None`` when it never does (the setting stays on the
plateau); per-run crossing steps are reported too.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp

from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.envs import FiniteMDPEnv
from torchrl_nsg.envs.generators import FiniteMDP, kakade_two_state
from torchrl_nsg.exact import average_reward
from torchrl_nsg.modules import FinitePolicy, SigmoidPolicy
from torchrl_nsg.objectives import KimuraACLoss, NTDLoss
from torchrl_nsg.training import train_online

__all__ = ["Fig33Config", "env_slices", "record_grid", "run", "train_population"]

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
class Fig33Config:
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
    progress: bool = True
    plot: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "n_runs", "n_records"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: must be a non-negative integer, got {self.seed!r}")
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
            for i, v in enumerate(values):
                check_in_range(f"{vname}[{i}]", v, 0.0, 1.0)
            for i, a in enumerate(rates):
                check_positive(f"{rname}[{i}]", a)


def record_grid(steps: int, n_records: int) -> list[int]:
    """Increasing step grid ``0 = t_0 < ... < t_K = steps``, geometric from step 1 (at most
    ``n_records + 1`` points)."""
    pts = {0, steps}
    for k in range(n_records):
        pts.add(round(steps ** (k / max(n_records - 1, 1))))
    return sorted(p for p in pts if 0 <= p <= steps)


def env_slices(env: FiniteMDPEnv, policy: FinitePolicy) -> Iterator[TensorDictBase]:
    """Endless ``[*env.batch_size, 1]`` slices: act with ``policy``, step ``env``, move on.

    Each yielded slice holds φ(s_t), a_t, r_{t+1}, φ(s_{t+1}) of the current θ (per-step updates:
    the policy acts with the parameters of the last optimizer step)."""
    td = env.reset()
    while True:
        with torch.no_grad():
            td = env.step(policy(td))
        yield td.unsqueeze(-1)
        td = step_mdp(td, keep_other=False)


def train_population(
    loss: torch.nn.Module,
    policy: FinitePolicy,
    env: FiniteMDPEnv,
    mdp: FiniteMDP,
    alpha_theta: float | torch.Tensor,
    grid: list[int],
    progress: bool = False,
    desc: str | None = None,
    buffers: tuple[str, ...] = (),
) -> dict[str, torch.Tensor]:
    """Per-step SGD training of ``loss`` on ``env`` slices (θ := θ + α_θ·direction; ``alpha_theta``
    a number or one value per learner ``[*pop]``), exact R(θ) and θ on ``grid``.

    Returns ``step [K]``, ``average_reward [K, *pop]``, ``theta [K, *pop, d]`` and, for each
    name in ``buffers``, that attribute of ``loss`` (e.g. ``"w"``, NTD's ŵ) at each grid point
    ``[K, *pop, ...]``."""
    hook = None
    if torch.is_tensor(alpha_theta):  # per learner: scale the gradient, SGD at lr = 1
        scale = alpha_theta.to(policy.theta.dtype).reshape(*alpha_theta.shape, 1)
        hook = policy.theta.register_hook(lambda g: g * scale)
        opt = torch.optim.SGD(policy.parameters(), lr=1.0)
    else:
        opt = torch.optim.SGD(policy.parameters(), lr=alpha_theta)
    data = env_slices(env, policy)
    rec: dict[str, list[torch.Tensor]] = {"average_reward": [], "theta": []}
    rec.update({k: [] for k in buffers})
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=grid[-1], desc=desc, leave=False, mininterval=0.5)
    done = 0
    for t in grid:
        if t > done:
            train_online(loss, opt, steps=t - done, data=data, record=(), progress=bar or False)
            done = t
        with torch.no_grad():
            pi, _ = policy.table(mdp.features)
            rec["average_reward"].append(average_reward(mdp.P, mdp.R, pi))
            rec["theta"].append(policy.theta.detach().clone())
            for k in buffers:
                rec[k].append(getattr(loss, k).detach().clone())
    if bar is not None:
        bar.close()
    if hook is not None:
        hook.remove()
    out = {k: torch.stack(v) for k, v in rec.items()}
    out["step"] = torch.tensor(grid)
    return out


def _first_crossing(steps: torch.Tensor, r: torch.Tensor, threshold: float) -> int | None:
    """First grid step with ``r > threshold`` (``r [K]``), ``None`` if never."""
    hit = (r > threshold).nonzero()
    return int(steps[hit[0, 0]]) if hit.numel() else None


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

    def per_learner(v: list[float]) -> float | torch.Tensor:
        if len(v) == 1:
            return float(v[0])
        return torch.tensor(v, dtype=torch.float64).repeat_interleave(cfg.n_runs)

    if algo == "ntd":
        loss = NTDLoss(
            policy,
            gamma=cfg.gamma,
            lam_w=0.0,
            beta=per_learner(values),
            alpha_w=cfg.alpha_w,
            alpha_v=cfg.alpha_v,
            lam_v=0.0,
        )
        desc = f"NTD beta={values}"
    else:
        loss = KimuraACLoss(
            policy, gamma=cfg.gamma, lam=per_learner(values), alpha_v=cfg.alpha_v, lam_v=0.0
        )
        desc = f"AC lambda={values}"
    return train_population(loss, policy, env, mdp, per_learner(alphas), grid, cfg.progress, desc)


def run(cfg: Fig33Config, out_dir: str | Path) -> dict:
    """Write ``fig3_3.png``, ``fig3_3.csv`` (per setting and grid step: mean/min/max R over the
    runs, mean θ) and ``summary.json``; return the summary."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # [10, 2] tensors: intra-op threads only add synchronization
    try:
        return _run(cfg, Path(out_dir))
    finally:
        torch.set_num_threads(threads)


def _run(cfg: Fig33Config, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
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
        n = cfg.n_runs
        for g, (v, _) in enumerate(group):
            part = {k: x if k == "step" else x[:, g * n : (g + 1) * n] for k, x in res.items()}
            populations[algo, v] = (part, wall)
    for algo, value, alpha in settings:
        res, wall = populations[algo, value]
        results[algo, value] = res
        group = "ntd_beta" if algo == "ntd" else "ac_lambda"
        key = f"{value:g}"
        steps, r = res["step"], res["average_reward"]
        mean_r = r.mean(-1)
        cross = _first_crossing(steps, mean_r, cfg.threshold)
        per_run = [_first_crossing(steps, r[:, i], cfg.threshold) for i in range(r.shape[1])]
        summary["steps_to_threshold"][group][key] = cross
        summary["per_run_steps_to_threshold"][group][key] = per_run
        summary["runs_reaching_threshold"][group][key] = sum(p is not None for p in per_run)
        summary["final_mean_reward"][group][key] = mean_r[-1].item()
        if cross is None:
            summary["on_plateau"][group].append(value)
        summary["wall_time_s"][f"{algo}_population"] = round(wall, 2)
        theta = res["theta"].mean(1)
        for k in range(steps.numel()):
            rows.append(
                [
                    algo,
                    key,
                    f"{alpha:g}",
                    int(steps[k]),
                    f"{mean_r[k]:.6f}",
                    f"{r[k].min():.6f}",
                    f"{r[k].max():.6f}",
                    f"{theta[k, 0]:.6f}",
                    f"{theta[k, 1]:.6f}",
                ]
            )
    with open(out_dir / "fig3_3.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            [
                "algo",
                "param",
                "alpha_theta",
                "step",
                "R_mean",
                "R_min",
                "R_max",
                "theta1_mean",
                "theta2_mean",
            ]
        )
        writer.writerows(rows)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if cfg.plot:
        _plot(cfg, results, out_dir / "fig3_3.png")
    return summary


def _plot(cfg: Fig33Config, results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.savefig(path, dpi=110)
    plt.close(fig)
