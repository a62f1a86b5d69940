"""Figure 5.1: unit-distance ellipses of the Riemannian metrics on Kakade's two-state MDP.

Thesis ch. 5.4: on the two-state MDP with one-hot features ψ(1) = [1, 0], ψ(2) = [0, 1] and
π(l|i) = σ(θᵀψ(i)), the θ phase plane is shaded by ln d(1)/d(2) and, at a grid of θ, the sets
Δθᵀ G(θ) Δθ = ε² are drawn for G = F_sa (ε² = 0.14), F̄_a (0.12) and I (0.35) — the values
printed under the thesis's panels. The thesis's claim: the minor axis of the F_sa ellipse (the
direction the metric penalizes most) follows the direction in which d changes fastest, i.e.
∇θ ln(d(1)/d(2)); Kakade's metric ignores it. We measure that alignment as
|cos| between the eigenvector of G's largest eigenvalue and ∇θ ln(d(1)/d(2)), averaged over the
grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._validation import check_in_range, check_int, check_list, check_positive
from torchrl_nsg.envs.generators import kakade_two_state
from torchrl_nsg.exact import analyze
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.modules import SigmoidPolicy

__all__ = ["Fig51Config", "metric_ellipses", "run"]

_METRIC_KEYS = {"F_sa": "fisher_state_action", "F_a": "fisher_action", "I": None}


@dataclass
class Fig51Config:
    """Phase-plane range, grid of ellipse centres, shading resolution and ε² per metric."""

    theta_min: float = -6.0
    theta_max: float = 6.0
    n_centres: int = 7
    n_shade: int = 121
    eps2: dict[str, float] = field(default_factory=lambda: {"F_sa": 0.14, "F_a": 0.12, "I": 0.35})
    #: shrink (uniformly: shape and orientation kept) any ellipse whose largest semi-axis exceeds
    #: 0.45 of the grid spacing, so that saturated regions (tiny metrics, huge ellipses) stay
    #: readable; ``False`` draws the exact sets.
    fit_cells: bool = True
    plot: bool = True

    def __post_init__(self) -> None:
        check_in_range("theta_min", self.theta_min, -50.0, 50.0)
        check_in_range("theta_max", self.theta_max, self.theta_min, 50.0, low_inclusive=False)
        check_int("n_centres", self.n_centres, 1)
        check_int("n_shade", self.n_shade, 2)
        check_list("eps2", list(self.eps2), among=_METRIC_KEYS)
        for k, v in self.eps2.items():
            check_positive(f"eps2.{k}", v)


def _grid(lo: float, hi: float, n: int) -> torch.Tensor:
    """``[n*n, 2]`` grid of θ (θ₁ fastest)."""
    axis = torch.linspace(lo, hi, n, dtype=torch.float64)
    t1, t2 = torch.meshgrid(axis, axis, indexing="xy")
    return torch.stack([t1.reshape(-1), t2.reshape(-1)], -1)


def metric_ellipses(theta: torch.Tensor) -> dict[str, torch.Tensor]:
    """Exact quantities at ``theta[N, 2]``: ``log_ratio`` ln d(1)/d(2) ``[N]``, its gradient
    ``[N, 2]`` and the metrics ``F_sa``, ``F_a``, ``I`` ``[N, 2, 2]``."""
    mdp = kakade_two_state()
    policy = SigmoidPolicy(2, population_shape=(theta.shape[0],), theta0=theta)
    with torch.no_grad():
        pi, score = policy.table(mdp.features)
        out = analyze(mdp.P, mdp.R, pi, score, natural=())
    d, lsd = out["stationary"], out["lsd"]
    res = {
        "log_ratio": (d[:, 0] / d[:, 1]).log(),
        "log_ratio_grad": lsd[:, 0] - lsd[:, 1],
        "I": torch.eye(2, dtype=theta.dtype).expand(theta.shape[0], 2, 2),
    }
    for name, key in _METRIC_KEYS.items():
        if key is not None:
            res[name] = out[key]
    return res


def _ellipse(G: torch.Tensor, eps2: float, n: int = 90) -> torch.Tensor:
    """Points Δθ with ΔθᵀGΔθ = ε² ``[n, 2]`` (G ``[2, 2]`` positive definite)."""
    evals, evecs = torch.linalg.eigh(G)
    t = torch.linspace(0, 2 * math.pi, n, dtype=G.dtype)
    circle = torch.stack([t.cos(), t.sin()], -1)
    return (circle * (eps2 / evals.clamp_min(1e-300)).sqrt()) @ evecs.T


@driver(lambda cfg: None)  # torch's threads
def run(cfg: Fig51Config, out_dir: Path) -> dict:
    """Write ``fig5_1.png``, ``fig5_1.csv`` (per centre and metric: eigenvalues and alignment) and
    ``summary.json``; return the summary."""
    centres = _grid(cfg.theta_min, cfg.theta_max, cfg.n_centres)
    q = metric_ellipses(centres)
    direction = q["log_ratio_grad"] / q["log_ratio_grad"].norm(dim=-1, keepdim=True)
    summary: dict = {"alignment_mean_abs_cos": {}, "eps2": dict(cfg.eps2)}
    rows = []
    for name in cfg.eps2:
        evals, evecs = torch.linalg.eigh(q[name])
        stiff = evecs[..., :, -1]  # eigenvector of the largest eigenvalue: the ellipse's minor axis
        cos = (stiff * direction).sum(-1).abs()
        # I has no preferred axis: its alignment is undefined
        summary["alignment_mean_abs_cos"][name] = None if name == "I" else cos.mean().item()
        for i in range(centres.shape[0]):
            at = [f"{centres[i, 0]:.6g}", f"{centres[i, 1]:.6g}"]
            rows.append([name, *at, f"{evals[i, 0]:.6e}", f"{evals[i, 1]:.6e}", f"{cos[i]:.6f}"])
    write_csv(
        out_dir / "fig5_1.csv",
        ["metric", "theta1", "theta2", "eig_min", "eig_max", "abs_cos_minor_axis"],
        rows,
    )
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, centres, out_dir / "fig5_1.png")
    return summary


def _plot(cfg: Fig51Config, centres: torch.Tensor, path: Path) -> None:
    plt = pyplot()

    shade = _grid(cfg.theta_min, cfg.theta_max, cfg.n_shade)
    ratio = metric_ellipses(shade)["log_ratio"].reshape(cfg.n_shade, cfg.n_shade)
    q = metric_ellipses(centres)
    names = list(cfg.eps2)
    spacing = (cfg.theta_max - cfg.theta_min) / max(cfg.n_centres - 1, 1)
    fig, axes = plt.subplots(1, len(names), figsize=(4.4 * len(names) + 1.0, 4.6), squeeze=False)
    extent = (cfg.theta_min, cfg.theta_max, cfg.theta_min, cfg.theta_max)
    titles = {"F_sa": r"$F_{s,a}$", "F_a": r"$\bar F_a$", "I": r"$I$"}
    for ax, name in zip(axes[0], names, strict=True):
        im = ax.imshow(ratio.numpy(), origin="lower", extent=extent, cmap="gray", aspect="equal")
        scaled = False
        for i in range(centres.shape[0]):
            delta = _ellipse(q[name][i], cfg.eps2[name])
            radius = delta.norm(dim=-1).max()
            if cfg.fit_cells and radius > 0.45 * spacing:
                delta = delta * (0.45 * spacing / radius)
                scaled = True
            pts = centres[i] + delta
            ax.plot(pts[:, 0], pts[:, 1], color="tab:red", lw=1.0)
        ax.set_xlim(cfg.theta_min, cfg.theta_max)
        ax.set_ylim(cfg.theta_min, cfg.theta_max)
        fitted = "\n(some scaled to fit)" if scaled else ""
        ax.set_title(
            rf"{titles[name]}: $\Delta\theta^\top G\,\Delta\theta = {cfg.eps2[name]}${fitted}",
            fontsize=10,
        )
        ax.set_xlabel(r"$\theta_1$")
        ax.set_ylabel(r"$\theta_2$")
    fig.colorbar(im, ax=axes[0].tolist(), label=r"$\ln d(1)/d(2)$", shrink=0.85)
    save_figure(fig, path)
