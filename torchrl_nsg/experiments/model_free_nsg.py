"""Model-free NSG against model-free Kakade NPG on the random MDPs of ch. 5.5.1.

The thesis compares the natural gradients on F_sa (NSG) and on Kakade's F̄_a only with the exact
model (figs 5.3–5.5; :mod:`torchrl_nsg.experiments.metric_comparison`). Here both are estimated from
samples:

* ``nsg`` — :class:`~torchrl_nsg.objectives.nsg.NSGLoss` (Theorem 3's reward regression on
  ψ + ∇̂ln d, LSLSD(0) critic on the policy's features, least-squares estimator, ι = 1, reward
  baseline ``nsg_baseline``, default the pair-feature fit ``"b"``);
* ``kakade_ntd`` — :class:`~torchrl_nsg.objectives.NTDLoss` (ch. 3.2, Algorithm 2: least-squares
  regression of TD errors on ψ, an LSTD(0) value critic, discount γ, λ_w = 0, ι = 0): Kakade's NPG
  of the discounted gradient, the thesis's model-free NPG;
* ``kakade_lsd`` — ``NSGLoss`` with ι = 0: Kakade's metric with the same γ-free gradient estimate
  as ``nsg``, which separates the effect of the metric from that of the gradient estimate.

**Populations.** For each |S| ∈ ``n_states`` one population of ``n_mdps`` learners: learner i has
its own MDP (:func:`~torchrl_nsg.envs.random_mdp`, R normalized so that max_θ R = 1, min_θ R = 0),
features, θ0 ~ N(0, 1) and chain (one :class:`~torchrl_nsg.envs.FiniteMDPEnv` with batch
``[n_mdps]``, one MDP per chain). The draws are shared by the algorithms (common random numbers).

**Learning-rate rule** (stated, not the thesis's: it prints none for ch. 5.5). After
``pre_steps`` environment steps with α = 0 (the estimators' statistics fill up), every slice of
``slice_len`` steps gives one update θ := θ + α ŵ with a constant α per algorithm (``alphas``),
followed by two safeguards: the step is shortened to
‖Δθ‖₂ ≤ ``max_step`` (a trust region against the huge estimates of poorly conditioned
regressions), and the logits u = Φθ are clipped to |u| ≤ ``max_logit`` (θ = Φ⁻¹u; the random
features are square and invertible). Natural-gradient estimates near saturated policies are large
(the metrics shrink), so in practice most updates are capped: the rule acts as a normalized step
of length ``max_step`` along ŵ, and α ∈ [0.02, 1] gave the same success rates at |S| = 10.
The logit bound is 5, not the 50 of the exact learners: a sampled learner has to keep exploring —
at |u| = 50 an action of probability e⁻⁵⁰ is never tried again and a wrongly saturated state is
never corrected (with the bound 50 the success rates at |S| = 10 were 0.28/0.22 instead of
0.36/0.36 after 5000 steps), while |u| ≤ 5 (every action ≥ 0.67%) still allows R > 0.95 on most
MDPs. Statistics are forgotten at rate ``beta`` per step (LSD critic, NSG regression and
baseline, NTD's A, b and its LSTD critic) since the policy moves.

**Runners.** ``slice_len = 1`` (default: an update after every transition, as every thesis
algorithm) runs on the per-step runner :func:`torchrl_nsg.training.run_online` (through
:func:`~torchrl_nsg.experiments._common.train_population`; the two safeguards are its
``on_step``). ``slice_len = T > 1`` keeps the TorchRL path it was written for:
:func:`torchrl_nsg.training.train_online` on env slices ``[n_mdps, T]`` with
``torch.optim.SGD(lr=α)`` and the safeguards in ``after_step``, the policy held fixed within a
slice. Both draw the actions from torch's global RNG (seeded per population) and the chains from
the env's own generator, so at T = 1 they give the same numbers to rounding.

**Measured.** The exact R(θ_t) of each learner's own MDP (:func:`torchrl_nsg.exact.average_reward`)
on ``n_records`` + 1 update counts; success = R(θ_T) > ``success_threshold`` (0.95 as in fig 5.4);
wall time per population.

**Observed** (seed 0, 50 MDPs per size, 20000 steps, ``slice_len = 10``, the earlier default):
success rates |S| = 3: nsg 0.86, kakade_ntd 0.96, kakade_lsd 0.98; |S| = 10: 0.36, 0.64, 0.64; |S| =
20: 0.14, 0.26, 0.14 (mean R(θ_T) 0.96/0.98/0.99, 0.82/0.92/0.91, 0.79/0.81/0.83; no divergence);
~10 min on a shared 2-core machine. Model-free, F_sa does *not* reproduce the advantage the exact
metric has (exact NSG with α = 0.1 reaches R > 0.95 on all 50 of the |S| = 10 MDPs in 2000 updates,
Kakade's exact NPG on 48): the F_s half of the estimated metric rests on the LSD estimate, whose
error grows as the policy saturates and the chain mixes slowly, and NSG's mean R stalls at ~0.82
from 5000 steps on while the Kakade learners keep improving.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_nsg._validation import check_in_range, check_positive
from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.envs.generators import FiniteMDP
from torchrl_nsg.exact import average_reward
from torchrl_nsg.experiments._common import (
    env_slices,
    save_figure,
    threads,
    train_population,
    write_csv,
    write_json,
)
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.objectives import NTDLoss
from torchrl_nsg.objectives.nsg import NSG_BASELINES, NSGLoss
from torchrl_nsg.training import train_online

__all__ = ["ALGORITHMS", "ModelFreeNSGConfig", "make_loss", "run", "run_population"]

#: algorithm key -> legend
ALGORITHMS = {
    "nsg": "model-free NSG (F_sa)",
    "kakade_ntd": "model-free Kakade NPG (NTD)",
    "kakade_lsd": "Kakade metric, LSD gradient (NSGLoss, iota=0)",
}


@dataclass
class ModelFreeNSGConfig:
    """Sizes, population, horizon, algorithms with their α, and the estimator constants."""

    n_states: list[int] = field(default_factory=lambda: [3, 10, 20])
    n_mdps: int = 50
    steps: int = 20000
    pre_steps: int = 500
    #: steps per update: 1 = per step on run_online; T > 1 = TorchRL slices (module docstring)
    slice_len: int = 1
    algorithms: list[str] = field(default_factory=lambda: ["nsg", "kakade_ntd", "kakade_lsd"])
    alphas: dict[str, float] = field(
        default_factory=lambda: {"nsg": 0.1, "kakade_ntd": 0.1, "kakade_lsd": 0.1}
    )
    beta: float = 0.999
    gamma: float = 0.95
    #: reward baseline of the NSGLoss learners: "b" (υᵀ[x(s) − x(s'); 1]) or "mean" (R̂)
    nsg_baseline: str = "b"
    max_step: float = 1.0
    max_logit: float = 5.0
    success_threshold: float = 0.95
    n_records: int = 20
    seed: int = 0
    #: torch intra-op threads during the run (the tensors are tiny; see fig4_4).
    threads: int = 1
    progress: bool = False
    plot: bool = True

    def __post_init__(self) -> None:
        for name in ("n_mdps", "steps", "slice_len", "n_records", "threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        for name in ("pre_steps", "seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {v!r}")
        if not self.n_states or len(set(self.n_states)) != len(self.n_states):
            raise ValueError(
                f"n_states: must be a non-empty list without repeats, got {self.n_states!r}"
            )
        for i, s in enumerate(self.n_states):
            if not isinstance(s, int) or isinstance(s, bool) or s < 2:
                raise ValueError(f"n_states[{i}]: must be an integer >= 2, got {s!r}")
        if not self.algorithms or len(set(self.algorithms)) != len(self.algorithms):
            raise ValueError(
                f"algorithms: must be a non-empty list without repeats, got {self.algorithms!r}"
            )
        for a in self.algorithms:
            if a not in ALGORITHMS:
                raise ValueError(f"algorithms: must be among {list(ALGORITHMS)}, got {a!r}")
            if a not in self.alphas:
                raise ValueError(f"alphas: no learning rate for algorithm {a!r}")
        for a, v in self.alphas.items():
            if a not in ALGORITHMS:
                raise ValueError(f"alphas: unknown algorithm {a!r}")
            check_positive(f"alphas.{a}", v)
        if self.nsg_baseline not in NSG_BASELINES:
            raise ValueError(
                f"nsg_baseline: must be one of {list(NSG_BASELINES)}, got {self.nsg_baseline!r}"
            )
        check_in_range("beta", self.beta, 0.0, 1.0, low_inclusive=False)
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_positive("max_step", self.max_step)
        check_in_range("max_logit", self.max_logit, 0.0, 700.0, low_inclusive=False)
        check_in_range("success_threshold", self.success_threshold, 0.0, 1.0)


def make_mdps(n_states: int, cfg: ModelFreeNSGConfig) -> FiniteMDP:
    """The ``n_mdps`` random MDPs of size ``n_states`` (batch ``[N]``), from ``cfg.seed``."""
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + n_states)
    return random_mdp(n_states, batch_shape=(cfg.n_mdps,), generator=gen)


def make_loss(name: str, policy: SigmoidPolicy, cfg: ModelFreeNSGConfig) -> torch.nn.Module:
    """The loss of algorithm ``name`` (a key of :data:`ALGORITHMS`) for ``policy`` ``[N]``."""
    if name in ("nsg", "kakade_lsd"):
        iota = 1.0 if name == "nsg" else 0.0
        # the critic re-checks its switch to rank-two updates every 10 steps (not every step:
        # on ill-conditioned statistics the failing checks dominated the run time)
        critic = LSDCritic(
            policy.n_features,
            policy.n_features,
            beta=cfg.beta,
            population_shape=policy.population_shape,
            check_every=10,
        )
        return NSGLoss(
            policy,
            critic,
            estimator="least_squares",
            iota=iota,
            beta=cfg.beta,
            baseline=cfg.nsg_baseline,
        )
    if name == "kakade_ntd":
        critic = LSTDLambdaValueCritic(
            policy.n_features,
            gamma=cfg.gamma,
            beta=cfg.beta,
            population_shape=policy.population_shape,
        )
        return NTDLoss(policy, critic, gamma=cfg.gamma, beta=cfg.beta, estimator="least_squares")
    raise ValueError(f"algorithms: unknown algorithm {name!r}")


class _Learner(torch.nn.Module):
    """Wraps a loss: records the exact ``average_reward`` ``[N]`` every ``every``-th call (at the
    θ that call sees) and, in ``after_step``, applies the step cap and the logit clip."""

    def __init__(
        self,
        loss: torch.nn.Module,
        policy: SigmoidPolicy,
        mdp: FiniteMDP,
        every: int,
        cfg: ModelFreeNSGConfig,
    ) -> None:
        super().__init__()
        self.loss, self.policy, self.mdp, self.every = loss, policy, mdp, every
        self.max_step, self.max_logit = cfg.max_step, cfg.max_logit
        self.calls = 0
        self.theta_before = policy.theta.detach().clone()
        self.clipped = torch.zeros(policy.population_shape, dtype=torch.long)

    def reward(self) -> torch.Tensor:
        with torch.no_grad():
            pi, _ = self.policy.table(self.mdp.features)
            return average_reward(self.mdp.P, self.mdp.R, pi)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        out = self.loss(td)
        if self.calls % self.every == 0:
            out["average_reward"] = self.reward()
        self.calls += 1
        self.theta_before = self.policy.theta.detach().clone()
        return out

    @torch.no_grad()
    def on_step(self, t: int, transition: object) -> None:
        """The per-step runner's hook (after step t's update): the safeguards of
        :meth:`after_step`, then θ as the next step's ``theta_before``."""
        self.after_step()
        self.theta_before = self.policy.theta.detach().clone()

    @torch.no_grad()
    def after_step(self) -> None:
        """Shorten the last update to ‖Δθ‖ ≤ ``max_step`` and clip the logits to
        |Φθ| ≤ ``max_logit`` (module docstring)."""
        theta = self.policy.theta
        step = theta - self.theta_before
        norm = step.norm(dim=-1, keepdim=True)
        scale = torch.where(norm > self.max_step, self.max_step / norm.clamp_min(1e-300), 1.0)
        theta.copy_(self.theta_before + scale * step)
        feats = self.mdp.features  # [N, S, S], square and invertible
        u = (feats @ theta.unsqueeze(-1)).squeeze(-1)
        over = (u.abs() > self.max_logit).any(-1)
        if over.any():
            uc = u.clamp(-self.max_logit, self.max_logit)
            fixed = torch.linalg.solve(feats[over], uc[over].unsqueeze(-1)).squeeze(-1)
            theta[over] = fixed
            self.clipped += over.long()


def run_population(
    name: str, n_states: int, cfg: ModelFreeNSGConfig, mdp: FiniteMDP, seed: int
) -> dict[str, torch.Tensor]:
    """One population of algorithm ``name`` on the ``n_mdps`` MDPs of size ``n_states``.

    Returns ``step`` ``[K]`` (env steps since pre-learning), ``average_reward`` ``[K, N]`` (exact
    R(θ_t); the last row is after the final update), ``diverged`` ``[N]``, ``clipped`` ``[N]``
    (number of updates whose logits were clipped) and ``wall_s`` (a 0-d tensor)."""
    with threads(cfg.threads):
        t0 = time.perf_counter()
        torch.manual_seed(seed)
        policy = SigmoidPolicy(n_states, population_shape=(cfg.n_mdps,), theta0=mdp.theta0)
        env = FiniteMDPEnv.from_mdp(mdp, seed=seed, validate=False)
        loss = make_loss(name, policy, cfg)
        T = cfg.slice_len
        updates = max(1, cfg.steps // T)
        every = max(1, updates // cfg.n_records)
        if T == 1:  # the per-step runner
            learner = _Learner(loss, policy, mdp, every, cfg)
            res = train_population(
                loss,
                policy,
                env,
                mdp,
                cfg.alphas[name],
                [*range(0, updates, every), updates],
                progress=cfg.progress,
                desc=f"{name} |S|={n_states}",
                max_abs_theta=None,
                pre_steps=cfg.pre_steps,
                on_step=learner.on_step,
            )
            reward = res["average_reward"]
            return {
                "step": res["step"],
                "average_reward": reward,
                "diverged": res["diverged"] | ~torch.isfinite(reward).all(0),
                "clipped": learner.clipped,
                "wall_s": torch.tensor(time.perf_counter() - t0),
            }
        data = env_slices(env, policy, T)
        pre = math.ceil(cfg.pre_steps / T)
        if pre:
            train_online(
                loss, torch.optim.SGD(policy.parameters(), lr=0.0), steps=pre, data=data, record=()
            )
        learner = _Learner(loss, policy, mdp, every, cfg)
        out = train_online(
            learner,
            torch.optim.SGD(policy.parameters(), lr=cfg.alphas[name]),
            steps=updates,
            data=data,
            record=("average_reward", "diverged"),
            record_every=every,
            progress=cfg.progress,
            desc=f"{name} |S|={n_states}",
        )
        reward = torch.cat([out["average_reward"], learner.reward().unsqueeze(0)])
        diverged = out["diverged"].any(0) | ~torch.isfinite(reward).all(0)
        steps = torch.cat([out["step"], torch.tensor([updates])]) * T
        wall = time.perf_counter() - t0
    return {
        "step": steps,
        "average_reward": reward,
        "diverged": diverged,
        "clipped": learner.clipped,
        "wall_s": torch.tensor(wall),
    }


def run(cfg: ModelFreeNSGConfig, out_dir: str | Path) -> dict:
    """Run every (|S|, algorithm) population; write ``model_free_nsg.png`` (mean R(θ_t) per size,
    and the success rates), ``model_free_nsg.csv`` (per size, algorithm and recorded step: mean
    and std of R and the fraction above the threshold) and ``summary.json`` (success rates,
    final mean R, divergences, wall times); return the summary."""
    with threads(cfg.threads):
        return _run(cfg, Path(out_dir))


def _run(cfg: ModelFreeNSGConfig, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    curves: dict[int, dict[str, dict[str, torch.Tensor]]] = {}
    rows = []
    summary: dict = {
        "n_mdps": cfg.n_mdps,
        "steps": cfg.steps,
        "pre_steps": cfg.pre_steps,
        "slice_len": cfg.slice_len,
        "alphas": {a: cfg.alphas[a] for a in cfg.algorithms},
        "success_threshold": cfg.success_threshold,
        "initial_mean_R": {},
        "success_rate": {},
        "final_mean_R": {},
        "n_diverged": {},
        "n_clipped_learners": {},
        "wall_time_s": {},
    }
    for S in cfg.n_states:
        mdp = make_mdps(S, cfg)
        curves[S] = {}
        key = str(S)
        for k, name in enumerate(cfg.algorithms):
            res = run_population(name, S, cfg, mdp, seed=cfg.seed + 1 + 1000 * k + S)
            curves[S][name] = res
            r, ok = res["average_reward"], ~res["diverged"]
            for i, s in enumerate(res["step"].tolist()):
                ri = r[i, ok]
                succ = (ri > cfg.success_threshold).double().mean().item() if ok.any() else 0.0
                rows.append(
                    [
                        S,
                        name,
                        s,
                        f"{ri.mean():.6f}",
                        f"{ri.std():.6f}",
                        f"{succ:.4f}",
                        int((~ok).sum()),
                    ]
                )
            final = torch.where(ok, r[-1], torch.zeros_like(r[-1]))
            summary["initial_mean_R"].setdefault(key, r[0].mean().item())
            summary["success_rate"].setdefault(key, {})[name] = (
                (final > cfg.success_threshold).double().mean().item()
            )
            summary["final_mean_R"].setdefault(key, {})[name] = r[-1, ok].mean().item()
            summary["n_diverged"].setdefault(key, {})[name] = int((~ok).sum())
            summary["n_clipped_learners"].setdefault(key, {})[name] = int(
                (res["clipped"] > 0).sum()
            )
            summary["wall_time_s"].setdefault(key, {})[name] = round(res["wall_s"].item(), 2)
    summary["total_wall_time_s"] = round(time.perf_counter() - t0, 1)
    header = ["n_states", "algorithm", "step", "mean_R", "std_R", "success_rate", "n_diverged"]
    write_csv(out_dir / "model_free_nsg.csv", header, rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, curves, summary, out_dir / "model_free_nsg.png")
    return summary


def _plot(cfg: ModelFreeNSGConfig, curves: dict, summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(cfg.n_states)
    fig, axes = plt.subplots(1, n + 1, figsize=(4.2 * (n + 1), 3.8), squeeze=False)
    for ax, S in zip(axes[0], cfg.n_states, strict=False):
        for name, res in curves[S].items():
            ok = ~res["diverged"]
            r = res["average_reward"][:, ok]
            ax.plot(res["step"].numpy(), r.mean(-1).numpy(), label=ALGORITHMS[name])
        ax.axhline(cfg.success_threshold, color="gray", lw=0.8, ls="--")
        ax.set_title(f"|S| = {S} ({cfg.n_mdps} MDPs)")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("mean R(θ)")
        ax.set_ylim(0, 1.02)
    axes[0][0].legend(fontsize=7)
    ax = axes[0][-1]
    for name in cfg.algorithms:
        rates = [summary["success_rate"][str(S)][name] for S in cfg.n_states]
        ax.plot(cfg.n_states, rates, marker="o", label=ALGORITHMS[name])
    ax.set_xlabel("|S|")
    ax.set_ylabel(f"success rate (R(θ_T) > {cfg.success_threshold})")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
