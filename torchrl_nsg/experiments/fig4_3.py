"""Figure 4.3: angle between policy-gradient estimates and the exact ∇R on the fig 4.2 MDP.

Setup (thesis ch. 4.4.2): ``n_runs`` runs of the 3-state MDP of fig 4.2
(:func:`torchrl_nsg.envs.gamma_trap_three_state`: θ_i ~ N(0, .5²), q_i ~ U[.95, 1],
c ~ U[.95, 1), 3 × 3 Gaussian features shared by the policy and every critic), the policy held
fixed, forgetting β = 1 for every estimator's statistics. Estimators (each a population of
``n_runs`` learners, one chain per run, all fed the same transitions):

* ``lslsd_none``, ``lslsd_b``, ``lslsd_b_star`` — LSLSD(0)-PG (:class:`LSLSDPGLoss`) without a
  baseline, with b(s, s') and with b*(s, s');
* ``gpomdp_v`` — GPOMDP:V(s) (:class:`GPOMDPLoss`, LSTD(0) value baseline, trace discount
  ``gamma``);
* ``actor_critic_v`` — Konda's actor-critic:V(s) (:class:`KondaActorCriticLoss`, LSTD(0) value
  baseline, discount ``gamma``, compatible critic trace λ = 0).

Each loss's ``set_exact_reference(P, R, features)`` gives its ``angle_to_exact`` (degrees) to the
exact ∇R (eq 2.8) after every slice; mean and standard deviation over the runs are plotted
against the number of steps.

Readings taken:

* **γ of the discounted comparators.** The thesis does not print the γ (GPOMDP's β) it used;
  default ``gamma = 0.99`` (configurable; the same default as the fig 4.4 experiment; it meets
  the trap condition γ² + γ > 2c/(2 − c) for about 85% of the c draws). GPOMDP and Konda's
  actor-critic estimate the *biased* gradient ∇^γR (eq 2.10), not ∇R, so their angle to ∇R
  has a floor: the exact angle between ∇^γR and ∇R (``exact.discounted``) is reported per run
  as ``bias_floor`` (mean/std).
* **Angles undefined** (a zero estimate, e.g. before the first step of a critic) are NaN and
  left out of the mean/std (their count is in the CSV).
* **Start state**: every chain starts from its stationary distribution (not printed).

Shapes: runs are the leading population dim ``N`` of MDP tensors ``[N, 3, 2, 3]``, the policy's
θ ``[N, 3]`` and every estimator's statistics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._validation import check_in_range, check_ints, check_list
from torchrl_nsg.envs.generators import gamma_trap_three_state
from torchrl_nsg.exact import analyze, discounted
from torchrl_nsg.experiments._common import (
    chapter4_loss,
    driver,
    pyplot,
    save_figure,
    write_csv,
    write_json,
)
from torchrl_nsg.modules import SigmoidPolicy
from torchrl_nsg.objectives._exact_reference import angle_degrees
from torchrl_nsg.populations import at_marks, checkpoints, simulate_chains, transitions
from torchrl_nsg.populations import nan_stats as _stats

__all__ = ["ESTIMATORS", "Fig43Config", "angle_curves", "run"]

#: estimator names in the thesis's legend order
ESTIMATORS = ("lslsd_none", "lslsd_b", "lslsd_b_star", "gpomdp_v", "actor_critic_v")
_LABELS = {
    "lslsd_none": "LSLSD-PG: none",
    "lslsd_b": "LSLSD-PG: b(s,s')",
    "lslsd_b_star": "LSLSD-PG: b*(s,s')",
    "gpomdp_v": "GPOMDP: V(s)",
    "actor_critic_v": "Actor-Critic: V(s)",
}


@dataclass
class Fig43Config:
    """Population size, steps, checkpoints, estimators and the comparators' discount γ."""

    n_runs: int = 2500
    steps: int = 3000
    n_checkpoints: int = 25
    estimators: list[str] = field(default_factory=lambda: list(ESTIMATORS))
    #: discount of GPOMDP (its trace β) and of Konda's actor-critic; not printed in the thesis
    gamma: float = 0.99
    q_low: float = 0.95
    q_high: float = 1.0
    theta_std: float = 0.5
    seed: int = 0
    plot: bool = True

    def __post_init__(self) -> None:
        check_ints(self, 1, "n_runs", "steps", "n_checkpoints")
        check_ints(self, 0, "seed")
        check_list("estimators", self.estimators, among=ESTIMATORS)
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_in_range("q_low", self.q_low, 0.0, 1.0)
        check_in_range("q_high", self.q_high, self.q_low, 1.0)
        check_in_range("theta_std", self.theta_std, 0.0, 10.0)


def angle_curves(cfg: Fig43Config) -> dict:
    """Angles ``[K, N]`` (degrees) per estimator at :func:`~fig4_1.checkpoints`, plus the exact
    angle between ∇^γR and ∇R ``[N]`` (``bias_floor``) and the step list."""
    gen = torch.Generator().manual_seed(cfg.seed)
    N = cfg.n_runs
    mdp = gamma_trap_three_state(
        batch_shape=(N,), q_range=(cfg.q_low, cfg.q_high), theta_std=cfg.theta_std, generator=gen
    )
    policy = SigmoidPolicy(mdp.n_features, population_shape=(N,), theta0=mdp.theta0)
    with torch.no_grad():
        pi, score = policy.table(mdp.features)
    grad = analyze(mdp.P, mdp.R, pi, score, natural=())["policy_gradient"]
    biased = discounted(mdp.P, mdp.R, pi, score, cfg.gamma)["biased_gradient"]
    states, actions = simulate_chains(mdp.P, pi, cfg.steps, gen)
    td = transitions(mdp.features, score, states, actions, R=mdp.R)
    marks = checkpoints(cfg.steps, cfg.n_checkpoints)
    out: dict = {"steps": marks, "bias_floor": angle_degrees(biased, grad), "angles": {}}
    for name in cfg.estimators:
        loss = chapter4_loss(name, policy, cfg.gamma, 1.0).set_exact_reference(
            mdp.P, mdp.R, mdp.features
        )
        out["angles"][name] = at_marks(td, marks, loss, lambda res: res["angle_to_exact"].detach())
    return out


@driver(lambda cfg: None)  # torch's threads
def run(cfg: Fig43Config, out_dir: Path) -> dict:
    """Write ``fig4_3.png`` (mean and std panels), ``fig4_3.csv`` (per estimator and step: mean,
    std and count of the angles) and ``summary.json`` (final mean/std per estimator, the smallest,
    the biased-gradient floor); return the summary."""
    res = angle_curves(cfg)
    marks = res["steps"]
    rows, final = [], {}
    for name, a in res["angles"].items():
        mean, std, n = _stats(a)
        final[name] = {"mean_deg": mean[-1].item(), "std_deg": std[-1].item(), "n": int(n[-1])}
        for i, t in enumerate(marks):
            rows.append([name, t, f"{mean[i]:.6f}", f"{std[i]:.6f}", int(n[i])])
    fm, fs, _ = _stats(res["bias_floor"])
    summary = {
        "final": final,
        "smallest_mean": min(final, key=lambda k: final[k]["mean_deg"]),
        "smallest_std": min(final, key=lambda k: final[k]["std_deg"]),
        "bias_floor_deg": {"gamma": cfg.gamma, "mean": fm.item(), "std": fs.item()},
        "n_runs": cfg.n_runs,
        "steps": cfg.steps,
    }
    header = ["estimator", "step", "angle_mean_deg", "angle_std_deg", "n_defined"]
    write_csv(out_dir / "fig4_3.csv", header, rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, res, out_dir / "fig4_3.png")
    return summary


def _plot(cfg: Fig43Config, res: dict, path: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    for name, a in res["angles"].items():
        mean, std, _ = _stats(a)
        axes[0].semilogx(res["steps"], mean.numpy(), label=_LABELS[name])
        axes[1].semilogx(res["steps"], std.numpy(), label=_LABELS[name])
    fm, _, _ = _stats(res["bias_floor"])
    axes[0].axhline(
        fm.item(), color="gray", ls=":", label=r"exact $\angle(\nabla^\gamma R, \nabla R)$"
    )
    for ax, what in zip(axes, ("(A) mean", "(B) standard deviation"), strict=True):
        ax.set_xlabel("time step")
        ax.set_ylabel("angle to exact PG [deg]")
        ax.set_title(f"{what} over {cfg.n_runs} runs")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"fig 4.2 MDP, policy fixed, β = 1; γ = {cfg.gamma} for GPOMDP:V and AC:V")
    fig.tight_layout()
    save_figure(fig, path)
