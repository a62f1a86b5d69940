"""Figure 4.1: LSLSD(λ) estimates of the LSD ∇θ ln d(s) on the stochastic torus (ch. 4.4.1).

Setup (thesis ch. 4.4 / 4.4.1): the one-dimensional torus of :func:`torchrl_nsg.envs.torus`,
q_s ~ U(.7, 1), features φ(s) ~ N(0, 1) used both by the sigmoid policy π(R|s) = σ(θᵀφ(s)) and as
the LSD critic's basis, θ ~ N(0, .5²), all drawn once per run and held fixed (no policy update).

* **A** — one run on a 3-state torus: the 3 × 3 = 9 elements of the LSLSD(0) estimate
  Ωᵀφ(s) ∈ R^d (s = 1..3, d = 3) against the analytic LSD (:func:`torchrl_nsg.exact.analyze`,
  key ``lsd``), over time.
* **B/C** — the relative error E_d[‖f* − f‖²]/E_d[‖f*‖²] (f = Ωᵀφ the estimate, f* = Ω*ᵀφ,
  E_d the stationary average over states), averaged over a population of ``n_runs`` runs on
  7-state tori, for several λ, with proper (B: φ ∈ R^7) and deficient (C: φ ∈ R^6) features.

Readings taken:

* **Ω*.** Proposition 7's Ω* is the d-weighted least-squares fit of the exact LSD on the basis,
  Ω* = (ΦᵀDΦ)⁻¹ΦᵀD ∇ln d. With proper features (|S| linearly independent φ(s)) the fit is exact,
  f* = ∇ln d; with deficient features f* is the projection, and the error of LSLSD(λ) to it
  contains the λ-dependent bias (zero in the limit λ → 1).
* **λ = 1.** The thesis plots λ ∈ {0, .3, .9, 1}; the LSD critic refuses λ = 1
  (docs/design.md, *LSLSD*), so the default ``lams`` runs λ = .99 in its place.
* **Start state.** Every chain starts from its stationary distribution (the thesis does not say);
  the estimator sees one transition per step and per run, β = 1, the critic's + sign
  (docs/design.md#lslsd-slip-2).
* **Relative error of a run** before the critic has any well-posed estimate is still defined
  (Ω starts at 0: error 1); the population mean is reported, and the median in the CSV.

Shapes: populations of runs are the leading batch dim ``N`` of every tensor (MDPs
``P [N, S, 2, S]``, features ``[N, S, e]``, critic statistics ``[N, ...]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._validation import check_in_range, check_int, check_ints, check_list
from torchrl_nsg.envs.generators import torus
from torchrl_nsg.exact import analyze
from torchrl_nsg.exact import lsd_projection as prop7_omega
from torchrl_nsg.exact import lsd_relative_error_d as relative_error
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.populations import at_marks, checkpoints, simulate_chains, transitions

__all__ = ["Fig41Config", "error_curves", "run", "time_course"]


@dataclass
class Fig41Config:
    """Sizes of panel A (one run) and panels B/C (a population), λ values, feature sizes."""

    #: panel A: states of the torus and steps of the single run
    states_a: int = 3
    steps_a: int = 2000
    #: panels B/C: states, population size, steps and number of (log-spaced) error checkpoints
    states: int = 7
    n_runs: int = 200
    steps: int = 10000
    n_checkpoints: int = 40
    #: λ of LSLSD(λ); λ = 1 is outside the critic's range [0, 1): .99 stands in for it
    lams: list[float] = field(default_factory=lambda: [0.0, 0.3, 0.9, 0.99])
    #: feature dimensions: proper (= states, panel B) and deficient (= states − 1, panel C)
    feature_sets: dict[str, int] = field(default_factory=lambda: {"proper": 7, "deficient": 6})
    q_low: float = 0.7
    q_high: float = 1.0
    theta_std: float = 0.5
    seed: int = 0
    plot: bool = True

    def __post_init__(self) -> None:
        check_ints(self, 3, "states_a", "states")
        check_ints(self, 1, "steps_a", "n_runs", "steps", "n_checkpoints")
        check_ints(self, 0, "seed")
        check_list(
            "lams",
            self.lams,
            item=lambda n, v: check_in_range(n, v, 0.0, 1.0, high_inclusive=False),
        )
        if not self.feature_sets:
            raise ValueError("feature_sets: must name at least one feature dimension")
        for name, e in self.feature_sets.items():
            check_int(f"feature_sets.{name}", e, 1)
            if e > self.states:
                raise ValueError(
                    f"feature_sets.{name}: at most states = {self.states} features (Ω* needs "
                    f"ΦᵀDΦ invertible), got {e}"
                )
        check_in_range("q_low", self.q_low, 0.0, 1.0)
        check_in_range("q_high", self.q_high, self.q_low, 1.0)
        check_in_range("theta_std", self.theta_std, 0.0, 10.0)


def _torus_population(S: int, e: int, N: int, cfg: Fig41Config, gen: torch.Generator) -> dict:
    mdp = torus(
        S,
        n_features=e,
        batch_shape=(N,),
        q_range=(cfg.q_low, cfg.q_high),
        theta_std=cfg.theta_std,
        generator=gen,
    )
    policy = SigmoidPolicy(e, population_shape=(N,), theta0=mdp.theta0)
    with torch.no_grad():
        pi, score = policy.table(mdp.features)
    ex = analyze(mdp.P, mdp.R, pi, score, natural=())
    return {"mdp": mdp, "pi": pi, "score": score, "d": ex["stationary"], "lsd": ex["lsd"]}


# ----- panels ----------------------------------------------------------------------------------
def time_course(cfg: Fig41Config) -> dict[str, torch.Tensor]:
    """Panel A: one run on a ``states_a``-state torus with proper features. Returns ``steps``
    ``[K]``, the LSLSD(0) estimate ``[K, S, d]`` at those steps and the exact LSD ``[S, d]``."""
    gen = torch.Generator().manual_seed(cfg.seed)
    S = cfg.states_a
    pop = _torus_population(S, S, 1, cfg, gen)
    td = transitions(
        pop["mdp"].features,
        pop["score"],
        *simulate_chains(pop["mdp"].P, pop["pi"], cfg.steps_a, gen),
    )
    critic = LSDCritic(S, S, lam=0.0, population_shape=(1,))
    marks = sorted(set(range(0, cfg.steps_a + 1, max(1, cfg.steps_a // 400))) | {cfg.steps_a})
    marks = [m for m in marks if m > 0]
    est = at_marks(td, marks, critic.update, lambda _: (pop["mdp"].features @ critic.omega)[0])
    return {"steps": torch.tensor(marks), "estimate": est, "exact": pop["lsd"][0]}


def error_curves(cfg: Fig41Config) -> dict[str, dict[float, torch.Tensor]]:
    """Panels B/C: relative error per run ``[K, N]`` at :func:`checkpoints`, per feature set and λ.
    Each feature set is its own population of ``n_runs`` MDPs; every λ sees the same chains."""
    out: dict[str, dict[float, torch.Tensor]] = {}
    marks = checkpoints(cfg.steps, cfg.n_checkpoints)
    for k, (name, e) in enumerate(cfg.feature_sets.items()):
        gen = torch.Generator().manual_seed(cfg.seed + 1 + k)
        pop = _torus_population(cfg.states, e, cfg.n_runs, cfg, gen)
        Phi = pop["mdp"].features
        f_star = Phi @ prop7_omega(pop["d"], pop["lsd"], Phi)
        td = transitions(
            Phi, pop["score"], *simulate_chains(pop["mdp"].P, pop["pi"], cfg.steps, gen)
        )
        out[name] = {}
        for lam in cfg.lams:
            critic = LSDCritic(e, e, lam=lam, population_shape=(cfg.n_runs,))
            errs, t0 = [], 0
            for t in marks:
                critic.update(td[:, t0:t])
                errs.append(relative_error(pop["d"], Phi @ critic.omega, f_star))
                t0 = t
            out[name][lam] = torch.stack(errs)
    return out


@driver(lambda cfg: None)  # torch's threads
def run(cfg: Fig41Config, out_dir: Path) -> dict:
    """Write ``fig4_1.png`` (3 panels), ``fig4_1.csv`` (mean and median relative error per step,
    λ and feature set) and ``summary.json`` (final errors, panel A's final max error); return
    the summary."""
    course = time_course(cfg)
    curves = error_curves(cfg)
    marks = checkpoints(cfg.steps, cfg.n_checkpoints)
    rows = []
    summary: dict = {
        "panel_a": {
            "states": cfg.states_a,
            "steps": cfg.steps_a,
            "final_max_abs_error": (course["estimate"][-1] - course["exact"]).abs().max().item(),
            "final_relative_error_uniform": (
                (course["estimate"][-1] - course["exact"]).pow(2).sum()
                / course["exact"].pow(2).sum()
            ).item(),
        },
        "final_relative_error_mean": {},
        "final_relative_error_median": {},
        "states": cfg.states,
        "n_runs": cfg.n_runs,
        "steps": cfg.steps,
        "lams": list(cfg.lams),
        "feature_sets": dict(cfg.feature_sets),
    }
    for name, per_lam in curves.items():
        summary["final_relative_error_mean"][name] = {}
        summary["final_relative_error_median"][name] = {}
        for lam, err in per_lam.items():
            mean, med = err.nanmean(-1), err.nanmedian(-1).values
            summary["final_relative_error_mean"][name][str(lam)] = mean[-1].item()
            summary["final_relative_error_median"][name][str(lam)] = med[-1].item()
            for i, t in enumerate(marks):
                rows.append(
                    [name, cfg.feature_sets[name], lam, t, f"{mean[i]:.6e}", f"{med[i]:.6e}"]
                )
    header = ["feature_set", "n_features", "lam", "step", "rel_error_mean", "rel_error_median"]
    write_csv(out_dir / "fig4_1.csv", header, rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, course, curves, marks, out_dir / "fig4_1.png")
    return summary


def _plot(cfg: Fig41Config, course: dict, curves: dict, marks: list[int], path: Path) -> None:
    plt = pyplot()

    n_sets = len(curves)
    fig, axes = plt.subplots(1, 1 + n_sets, figsize=(5.2 * (1 + n_sets), 4.4))
    ax = axes[0]
    S, d = course["exact"].shape
    colours = plt.get_cmap("tab10")
    steps = course["steps"].numpy()
    for s in range(S):
        for j in range(d):
            col = colours((s * d + j) % 10)
            ax.plot(steps, course["estimate"][:, s, j].numpy(), color=col, lw=1.0)
            ax.axhline(course["exact"][s, j].item(), color=col, ls=":", lw=1.0)
    ax.set_xlabel("time step")
    ax.set_ylabel(r"$\hat\nabla_\theta \ln d(s)$ (solid), exact (dotted)")
    ax.set_title(f"(A) LSLSD(0), {S}-state torus, one run")
    for k, (name, per_lam) in enumerate(curves.items()):
        ax = axes[1 + k]
        for lam, err in per_lam.items():
            ax.loglog(marks, err.nanmean(-1).numpy(), label=rf"$\lambda$ = {lam}")
        e = cfg.feature_sets[name]
        ax.set_title(
            f"({chr(ord('B') + k)}) {name}: " + rf"$\phi\in\mathbb{{R}}^{e}$, |S| = {cfg.states}"
        )
        ax.set_xlabel("time step")
        ax.set_ylabel(f"relative error (mean of {cfg.n_runs} runs)")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)
