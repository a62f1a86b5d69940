"""Model-free NSG against model-free Kakade NPG on the random MDPs of ch. 5.5.1.

The thesis compares the natural gradients on F_sa (NSG) and on Kakade's F̄_a only with the exact
model (figs 5.3–5.5; :mod:`torchrl_nsg.experiments.metric_comparison`). Here both are estimated from
samples (beyond the thesis: ch. 5.3 says the implementation "has not been discussed"; the
estimator's readings and the study's findings: docs/design.md, *Model-free NSG centering*). The
learners (keys of :data:`ALGORITHMS`):

* ``nsg`` — the thesis-exact estimate: :class:`~torchrl_nsg.objectives.nsg.NSGLoss` (Theorem 3's
  reward regression on ψ + ∇̂ln d, LSLSD(0) critic on the policy's features, least squares,
  ι = 1, reward baseline ``nsg_baseline``, default the pair-feature fit ``"b"``);
* ``nsg_exact_lsd`` — the ablation with the exact ∇ln d of the current θ where the learned
  Ωᵀφ(s) goes (:class:`~torchrl_nsg.objectives.ExactLSD`);
* ``kakade_ntd`` — :class:`~torchrl_nsg.objectives.NTDLoss` (ch. 3.2, Algorithm 2, an LSTD(0)
  value critic, discount γ, λ_w = 0, ι = 0): the thesis's model-free NPG;
* ``*_active_set`` — the same learner with the active-set box step
  (:class:`~torchrl_nsg.objectives.LogitBox`, ``active_set=True``; the others clip);
* options kept available: ``kakade_lsd`` (``NSGLoss`` with ι = 0), ``nsg_td`` / ``kakade_td``
  (``baseline_fit="td"`` with ``target_lsd=False``), ``nsg_adaptive`` (``nsg_td`` with ι per
  learner from :class:`~torchrl_nsg.objectives.SplitHalfIota`, blocks of ``iota_block``).

**Populations.** For each |S| ∈ ``n_states`` one population of ``n_mdps`` learners, each with
its own MDP (:func:`~torchrl_nsg.envs.random_mdp`), features, θ0 ~ N(0, 1) and chain. The MDPs
and the action uniforms' seed are shared by the algorithms (common random numbers: success
differences are paired).

**Update rule** (stated, not the thesis's). After ``pre_steps`` environment steps with α = 0,
every step gives one update θ := θ + α ŵ with a constant α per algorithm and size, then the step
is shortened to ‖Δθ‖₂ ≤ ``max_step`` and the logits u = Φθ kept in |u| ≤ ``max_logit`` (5, not
the exact learners' 50: a sampled learner has to keep exploring; every action ≥ 0.67 %).
Statistics are forgotten at rate ``beta`` per step since the policy moves.

**Box** (``box`` of the learner; docs/design.md, *Model-free NSG centering*): ``"clip"`` takes
the step, then clips the logits; ``"active_set"`` holds the logits at the bound whose metric
gradient points outward and takes the natural step restricted to the free ones
(:meth:`~torchrl_nsg.objectives.LogitBox.free_step`, with the loss's own metric estimate). With
the exact model (:func:`exact_population`; α = 0.1, the same cap, 2000 steps, 100 MDPs of size
10) the clip leaves NSG at 53 % success against Kakade's 91 %, the active-set step gives 94 % /
94 % (87 % / 97 % with the bound 50).

**α per algorithm** (``alpha_sweep``; otherwise ``alphas``). Per size and algorithm one
population of ``len(sweep_alphas) × sweep_mdps`` learners on held-out MDPs (seeds
``SWEEP_SEED_OFFSET + 1000 seed + |S|``, disjoint from the evaluation's ``1000 seed + |S|``);
:func:`choose_alphas` takes the largest success rate, then the fewest median steps to success,
then the smaller α. The table is ``alpha_sweep.csv`` (chosen rows marked).

**Runners.** ``slice_len = 1`` (default) runs per step on
:func:`~torchrl_nsg.populations.run_population` (the safeguards, the oracle's refresh and the
ι criterion are its ``on_step``); ``slice_len = T > 1`` trains on env slices ``[n_mdps, T]``
through :func:`torchrl_nsg.training.train_online` (``nsg``, ``kakade_*`` with the clip); at T = 1
the two give the same numbers to rounding.

**Measured.** The exact R(θ_t) of each learner's own MDP on ``n_records`` + 1 update counts;
success = R(θ_T) > ``success_threshold`` with its binomial standard error and the paired
difference to ``kakade_ntd``; for the learned LSD critics the d-weighted relative error
(:func:`~torchrl_nsg.objectives.exact_lsd.lsd_relative_error`); wall time per population.
Finished populations are checkpointed (``checkpoints/``) and reused by a rerun of the same
config. Observed: docs/results.md, *Model-free NSG, fairly compared*.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._io import load_or_compute
from torchrl_nsg._validation import (
    check_choice,
    check_in_range,
    check_ints,
    check_list,
    check_positive,
)
from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.envs.generators import FiniteMDP
from torchrl_nsg.experiments._common import (
    choose_step_size,
    driver,
    pyplot,
    run_hash,
    save_figure,
    write_csv,
    write_json,
)
from torchrl_nsg.modules import LSTDLambdaValueCritic, SigmoidPolicy
from torchrl_nsg.modules.lsd_critic import LSDCritic
from torchrl_nsg.objectives import (
    NSG_BASELINES,
    ExactLSD,
    LogitBox,
    SplitHalfIota,
    build_loss,
)
from torchrl_nsg.populations import (
    boxed_population,
    exact_boxed_reward,
    first_crossing,
    quartiles,
)
from torchrl_nsg.training import threads

__all__ = [
    "ALGORITHMS",
    "ModelFreeNSGConfig",
    "choose_alphas",
    "exact_population",
    "make_loss",
    "make_mdps",
    "run",
    "run_population",
    "sweep_population",
]

#: algorithm key -> legend
ALGORITHMS = {
    "nsg": "NSG (thesis: iota=1, learned LSD)",
    "nsg_exact_lsd": "NSG, exact LSD, sampled regression",
    "nsg_active_set": "NSG, active-set box step",
    "nsg_exact_lsd_active_set": "NSG, exact LSD, active-set box step",
    "nsg_td": "NSG, TD baseline, LSD-free target",
    "nsg_td_active_set": "NSG, TD baseline, LSD-free target, active-set box step",
    "nsg_adaptive": "NSG, TD baseline, split-half iota",
    "nsg_adaptive_active_set": "NSG, TD baseline, split-half iota, active-set box step",
    "kakade_ntd": "Kakade NPG (NTD)",
    "kakade_ntd_active_set": "Kakade NPG (NTD), active-set box step",
    "kakade_lsd": "Kakade metric, LSD gradient (NSGLoss, iota=0)",
    "kakade_td": "Kakade metric, TD baseline (NSGLoss, iota=0)",
    "kakade_td_active_set": "Kakade metric, TD baseline, active-set box step",
}

#: how a learner keeps its logits in the box |u| <= max_logit (module docstring, *Box*)
BOXES = ("clip", "active_set")


#: the :class:`NSGLoss` learners and their ι (the others: ``kakade_ntd``, an NTDLoss)
_NSG_IOTA = {
    "nsg": 1.0,
    "nsg_exact_lsd": 1.0,
    "nsg_td": 1.0,
    "nsg_adaptive": 1.0,
    "kakade_lsd": 0.0,
    "kakade_td": 0.0,
}
#: ... whose baseline is the TD fit with the LSD-free target
_TD = {"nsg_td", "nsg_adaptive", "kakade_td"}
#: ... whose LSD is the exact one (:class:`~torchrl_nsg.objectives.ExactLSD`)
_EXACT_LSD = {"nsg_exact_lsd"}
#: ... whose ι follows :class:`~torchrl_nsg.objectives.SplitHalfIota`
_ADAPTIVE = {"nsg_adaptive"}


def _base(name: str) -> tuple[str, str]:
    """``(loss key, box)`` of an algorithm key (the ``_active_set`` suffix names the box)."""
    if name.endswith("_active_set"):
        return name[: -len("_active_set")], "active_set"
    return name, "clip"


#: offset of the held-out sweep MDPs' generator seeds (evaluation: ``1000 seed + |S|``)
SWEEP_SEED_OFFSET = 10**6


@dataclass
class ModelFreeNSGConfig:
    """Sizes, population, horizon, algorithms with their α, the α sweep, the estimator
    constants and the ι criterion (module docstring)."""

    n_states: list[int] = field(default_factory=lambda: [3, 10, 20])
    n_mdps: int = 100
    steps: int = 3000
    pre_steps: int = 500
    #: steps per update: 1 = per step on run_online; T > 1 = TorchRL slices (module docstring)
    slice_len: int = 1
    algorithms: list[str] = field(
        default_factory=lambda: [
            "nsg",
            "nsg_exact_lsd",
            "nsg_active_set",
            "nsg_exact_lsd_active_set",
            "kakade_ntd",
            "kakade_ntd_active_set",
        ]
    )
    alphas: dict[str, float] = field(default_factory=lambda: {a: 0.1 for a in ALGORITHMS})
    #: choose α per (|S|, algorithm) by a sweep on held-out MDPs (module docstring)
    alpha_sweep: bool = False
    sweep_alphas: list[float] = field(default_factory=lambda: [0.1, 0.3, 1.0])
    sweep_mdps: int = 10
    beta: float = 0.999
    gamma: float = 0.95
    #: reward baseline of the thesis NSGLoss learners: "b" (υᵀ[x(s) − x(s'); 1]) or "mean" (R̂)
    nsg_baseline: str = "b"
    #: block length of the split-half ι criterion (SplitHalfIota)
    iota_block: int = 100
    max_step: float = 1.0
    max_logit: float = 5.0
    success_threshold: float = 0.95
    n_records: int = 20
    seed: int = 0
    #: torch intra-op threads during the run (the tensors are tiny; see fig4_4).
    threads: int = 1
    #: reuse the populations a killed run of the same config finished (``checkpoints/``)
    resume: bool = True
    progress: bool = False
    plot: bool = True

    def __post_init__(self) -> None:
        check_ints(self, 1, "n_mdps", "steps", "slice_len", "n_records", "threads", "sweep_mdps")
        check_ints(self, 1, "iota_block")
        check_ints(self, 0, "pre_steps", "seed")
        if self.seed >= 1000:
            raise ValueError(f"seed: must be < 1000 (held-out MDP seeds), got {self.seed}")
        check_list("n_states", self.n_states, distinct=True, item=_check_size)
        check_list("algorithms", self.algorithms, among=ALGORITHMS, distinct=True)
        for a, v in self.alphas.items():
            check_choice("alphas", a, ALGORITHMS)
            check_positive(f"alphas.{a}", v)
        for a in self.algorithms:
            if a not in self.alphas and not self.alpha_sweep:
                raise ValueError(f"alphas: no learning rate for algorithm {a!r}")
        check_list("sweep_alphas", self.sweep_alphas, distinct=True, item=check_positive)
        if self.alpha_sweep and self.slice_len != 1:
            raise ValueError("alpha_sweep: the sweep runs on the per-step runner (slice_len = 1)")
        check_choice("nsg_baseline", self.nsg_baseline, NSG_BASELINES)
        check_in_range("beta", self.beta, 0.0, 1.0, low_inclusive=False)
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_positive("max_step", self.max_step)
        check_in_range("max_logit", self.max_logit, 0.0, 700.0, low_inclusive=False)
        check_in_range("success_threshold", self.success_threshold, 0.0, 1.0)


def _check_size(name: str, s: object) -> None:
    if not isinstance(s, int) or isinstance(s, bool) or s < 2 or s >= 1000:
        raise ValueError(f"{name}: must be an integer in [2, 999], got {s!r}")


def make_mdps(n_states: int, cfg: ModelFreeNSGConfig, held_out: bool = False) -> FiniteMDP:
    """The ``n_mdps`` random MDPs of size ``n_states`` (batch ``[N]``) from the generator seed
    ``1000 seed + n_states``; ``held_out=True``: the ``sweep_mdps`` MDPs of the α sweep, from
    ``SWEEP_SEED_OFFSET + 1000 seed + n_states`` (disjoint from every evaluation seed, since
    seed < 1000 and |S| < 1000)."""
    base = cfg.seed * 1000 + n_states
    gen = torch.Generator().manual_seed(base + (SWEEP_SEED_OFFSET if held_out else 0))
    n = cfg.sweep_mdps if held_out else cfg.n_mdps
    return random_mdp(n_states, batch_shape=(n,), generator=gen)


def make_loss(name: str, policy: SigmoidPolicy, cfg: ModelFreeNSGConfig) -> torch.nn.Module:
    """The loss of algorithm ``name`` (a key of :data:`ALGORITHMS`) for ``policy`` ``[N]``.

    The exact-LSD learners get a critic that is never trained (``train_critic=False``); its Ω
    is kept at the exact LSD by an :class:`ExactLSD` (:func:`run_population`); the box of
    ``*_active_set`` keys is the learner's, not the loss's."""
    name, _ = _base(name)
    if name in _NSG_IOTA:
        td = name in _TD
        # the critic re-checks its switch to rank-two updates every 10 steps (not every step:
        # on ill-conditioned statistics the failing checks dominated the run time)
        critic = LSDCritic(
            policy.n_features,
            policy.n_features,
            beta=cfg.beta,
            population_shape=policy.population_shape,
            check_every=10,
        )
        return build_loss(
            "nsg",
            policy,
            critic,
            estimator="least_squares",
            iota=_NSG_IOTA[name],
            beta=cfg.beta,
            baseline="b" if td else cfg.nsg_baseline,
            train_critic=name not in _EXACT_LSD,
            baseline_fit="td" if td else "least_squares",
            target_lsd=not td,
        )
    if name == "kakade_ntd":
        critic = LSTDLambdaValueCritic(
            policy.n_features,
            gamma=cfg.gamma,
            beta=cfg.beta,
            population_shape=policy.population_shape,
        )
        return build_loss(
            "ntd", policy, critic, gamma=cfg.gamma, beta=cfg.beta, estimator="least_squares"
        )
    raise ValueError(f"algorithms: unknown algorithm {name!r}")


def exact_population(
    name: str, mdp: FiniteMDP, cfg: ModelFreeNSGConfig, alpha: float, steps: int, box: str
) -> torch.Tensor:
    """The exact-model counterpart of the study's safeguards
    (:func:`~torchrl_nsg.populations.exact_boxed_reward` with ``cfg``'s cap and box, ``box``
    ``"clip"`` or ``"active_set"``): the exact R(θ_T) ``[N]`` (module docstring, *Box*)."""
    _check_box(box)
    safe = LogitBox(mdp.features, cfg.max_step, cfg.max_logit, box == "active_set")
    return exact_boxed_reward(name, mdp, alpha, steps, safe)


def _check_box(box: str) -> None:
    if box not in BOXES:
        raise ValueError(f"box: must be one of {list(BOXES)}, got {box!r}")


def run_population(
    name: str,
    n_states: int,
    cfg: ModelFreeNSGConfig,
    mdp: FiniteMDP,
    seed: int,
    alpha: float | torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """One population of algorithm ``name`` on the MDPs ``mdp`` (batch ``[N]``) of size
    ``n_states``, with step size ``alpha`` (default ``cfg.alphas[name]``; per-step runner: one
    number or one per learner ``[N]``), through :func:`~torchrl_nsg.populations.boxed_population`
    (its records; ``lsd_error`` for a learned LSD critic, ``iota`` for ``nsg_adaptive``) and
    ``wall_s`` (a 0-d tensor)."""
    alpha = cfg.alphas[name] if alpha is None else alpha
    base, box = _base(name)
    T = cfg.slice_len
    if T > 1 and torch.is_tensor(alpha):
        raise ValueError("alpha: one number per population on the slice path (slice_len > 1)")
    if T > 1 and (box != "clip" or base in _EXACT_LSD | _ADAPTIVE):
        raise ValueError(f"algorithms: {name!r} needs the per-step runner (slice_len = 1)")
    N = mdp.P.shape[0]
    with threads(cfg.threads):
        t0 = time.perf_counter()
        torch.manual_seed(seed)
        policy = SigmoidPolicy(n_states, population_shape=(N,), theta0=mdp.theta0)
        env = FiniteMDPEnv.from_mdp(mdp, seed=seed, validate=False)
        loss = make_loss(name, policy, cfg)
        updates = max(1, cfg.steps // T)
        safe = LogitBox(mdp.features, cfg.max_step, cfg.max_logit, box == "active_set")
        exact = base in _EXACT_LSD
        out = boxed_population(
            loss,
            policy,
            env,
            mdp,
            alpha,
            safe,
            updates=updates,
            every=max(1, updates // cfg.n_records),
            slice_len=T,
            pre_steps=cfg.pre_steps,
            oracle=ExactLSD(loss.lsd_critic, policy, mdp.P, mdp.features) if exact else None,
            iota_rule=SplitHalfIota(loss, cfg.iota_block) if base in _ADAPTIVE else None,
            lsd_error=base in _NSG_IOTA and not exact,
            progress=cfg.progress,
            desc=f"{name} |S|={n_states}",
        )
        out["wall_s"] = torch.tensor(time.perf_counter() - t0)
        return out


def sweep_population(
    name: str, n_states: int, cfg: ModelFreeNSGConfig, seed: int
) -> tuple[list[dict], dict[str, torch.Tensor]]:
    """The α sweep of algorithm ``name`` at size ``n_states``: one population of
    ``len(sweep_alphas) × sweep_mdps`` learners, learner k·M + m running α_k on held-out MDP m
    (:func:`make_mdps` with ``held_out=True``), the same steps as the evaluation. Returns one
    row per α (``alpha``, ``success_rate`` = fraction with R(θ_T) > threshold,
    ``steps_to_success_median`` = median over the M learners of the first recorded step with
    R > threshold, ``inf`` where more than half never cross, ``final_mean_R``) and the
    population's results."""
    held = make_mdps(n_states, cfg, held_out=True)
    K, M = len(cfg.sweep_alphas), held.P.shape[0]
    mdp = held.repeat(K)
    alpha = torch.tensor(cfg.sweep_alphas, dtype=mdp.P.dtype).repeat_interleave(M)
    res = run_population(name, n_states, cfg, mdp, seed, alpha=alpha)
    r = res["average_reward"]
    ok = ~res["diverged"]
    final = torch.where(ok, r[-1], torch.zeros_like(r[-1]))
    rows = []
    for k, a in enumerate(cfg.sweep_alphas):
        sl = slice(k * M, (k + 1) * M)
        hits = []
        for i in range(k * M, (k + 1) * M):
            h = first_crossing(res["step"], r[:, i], cfg.success_threshold)
            hits.append(math.inf if (h is None or not bool(ok[i])) else float(h))
        hits.sort()
        med = hits[(M - 1) // 2] if M % 2 else 0.5 * (hits[M // 2 - 1] + hits[M // 2])
        rows.append(
            {
                "n_states": n_states,
                "algorithm": name,
                "alpha": float(a),
                "success_rate": (final[sl] > cfg.success_threshold).double().mean().item(),
                "steps_to_success_median": med,
                "final_mean_R": final[sl].mean().item(),
            }
        )
    return rows, res


def choose_alphas(rows: list[dict]) -> dict[tuple[int, str], float]:
    """Per (``n_states``, ``algorithm``) the α of the sweep rows by
    :func:`~torchrl_nsg.experiments._common.choose_step_size` (largest success rate, then the
    fewest median steps to success, then the smaller α; one held-out population per size)."""
    return choose_step_size(rows, lambda r: (int(r["n_states"]), r["algorithm"]), "alpha")


def _cached(cfg: ModelFreeNSGConfig, ckpt: Path, tag: str, fn):
    """``fn()``, or its saved value from a finished population of the same config and steps."""
    key = f"{run_hash(cfg)}:{cfg.steps}"
    return load_or_compute(ckpt / f"{tag}.pt", key, fn, read=cfg.resume, weights_only=False)[0]


@driver(lambda cfg: cfg.threads)
def run(cfg: ModelFreeNSGConfig, out_dir: Path) -> dict:
    """Run the α sweep (``alpha_sweep``) and every (|S|, algorithm) population; write
    ``model_free_nsg.png`` (mean R(θ_t) per size, the success rates, the LSD critics' relative
    error), ``model_free_nsg.csv`` (per size, algorithm and recorded step: mean and std of R,
    the fraction above the threshold, the median LSD relative error), ``alpha_sweep.csv``
    (with ``alpha_sweep``: one row per size, algorithm and swept α, the chosen ones marked)
    and ``summary.json`` (per size and algorithm: α used, success rate and its standard error,
    the paired success difference to ``kakade_ntd``, final mean R, divergences, the LSD error
    and ι trajectories, wall times); return the summary. Finished populations are kept in
    ``checkpoints/`` and reused by a rerun of the same config (``resume``)."""
    ckpt = out_dir / "checkpoints"
    ckpt.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    chosen: dict[tuple[int, str], float] = {}
    sweep_wall: dict[str, dict[str, float]] = {}
    if cfg.alpha_sweep:
        rows = []
        for S in cfg.n_states:
            for name in cfg.algorithms:
                r, wall = _cached(
                    cfg,
                    ckpt,
                    f"sweep_{S}_{name}",
                    lambda S=S, name=name: (lambda out: (out[0], out[1]["wall_s"].item()))(
                        sweep_population(name, S, cfg, seed=cfg.seed + 500 + S)
                    ),
                )
                rows.extend(r)
                sweep_wall.setdefault(str(S), {})[name] = round(wall, 2)
        chosen = choose_alphas(rows)
        header = [
            "n_states", "algorithm", "alpha", "success_rate", "steps_to_success_median",
            "final_mean_R", "chosen",
        ]  # fmt: skip
        write_csv(
            out_dir / "alpha_sweep.csv",
            header,
            [
                [
                    r["n_states"], r["algorithm"], r["alpha"], f"{r['success_rate']:.4f}",
                    r["steps_to_success_median"], f"{r['final_mean_R']:.6f}",
                    int(chosen[(r["n_states"], r["algorithm"])] == r["alpha"]),
                ]
                for r in rows
            ],
        )  # fmt: skip
    else:
        chosen = {(S, a): cfg.alphas[a] for S in cfg.n_states for a in cfg.algorithms}
    curves: dict[int, dict[str, dict[str, torch.Tensor]]] = {}
    rows = []
    summary: dict = {
        "n_mdps": cfg.n_mdps,
        "steps": cfg.steps,
        "pre_steps": cfg.pre_steps,
        "slice_len": cfg.slice_len,
        "alpha_sweep": cfg.alpha_sweep,
        "alphas": {},
        "success_threshold": cfg.success_threshold,
        "initial_mean_R": {},
        "success_rate": {},
        "success_se": {},
        "success_diff_vs_kakade_ntd": {},
        "final_mean_R": {},
        "final_R_se": {},
        "n_diverged": {},
        "n_clipped_learners": {},
        "lsd_error_quartiles": {},
        "iota_mean": {},
        "record_steps": {},
        "wall_time_s": {},
        "sweep_wall_time_s": sweep_wall,
    }
    for S in cfg.n_states:
        mdp = make_mdps(S, cfg)
        curves[S] = {}
        key = str(S)
        for name in cfg.algorithms:
            alpha = chosen[(S, name)]
            res = _cached(
                cfg,
                ckpt,
                f"eval_{S}_{name}",
                lambda S=S, name=name, alpha=alpha, mdp=mdp: run_population(
                    name, S, cfg, mdp, seed=cfg.seed + 1 + S, alpha=alpha
                ),
            )
            curves[S][name] = res
            r, ok = res["average_reward"], ~res["diverged"]
            lsd = res.get("lsd_error")
            for i, s in enumerate(res["step"].tolist()):
                ri = r[i, ok]
                succ = (ri > cfg.success_threshold).double().mean().item() if ok.any() else 0.0
                err = "" if lsd is None else f"{lsd[i].median():.6f}"
                rows.append(
                    [
                        S, name, s, f"{ri.mean():.6f}", f"{ri.std():.6f}", f"{succ:.4f}",
                        int((~ok).sum()), err,
                    ]
                )  # fmt: skip
            hit = (torch.where(ok, r[-1], 0.0) > cfg.success_threshold).double()
            p, n = hit.mean().item(), hit.numel()
            summary["record_steps"].setdefault(key, res["step"].tolist())
            summary["initial_mean_R"].setdefault(key, r[0].mean().item())
            iota = res.get("iota")
            entry = {
                "alphas": alpha,
                "success_rate": p,
                "success_se": math.sqrt(p * (1 - p) / n),
                "final_mean_R": r[-1, ok].mean().item(),
                "final_R_se": r[-1, ok].std().item() / math.sqrt(max(int(ok.sum()), 1)),
                "n_diverged": int((~ok).sum()),
                "n_clipped_learners": int((res["clipped"] > 0).sum()),
                "lsd_error_quartiles": None if lsd is None else quartiles(lsd),
                "iota_mean": None
                if iota is None
                else [round(v, 4) for v in iota.mean(-1).tolist()],
                "wall_time_s": round(res["wall_s"].item(), 2),
            }
            for k, v in entry.items():
                if v is not None:
                    summary[k].setdefault(key, {})[name] = v
        if "kakade_ntd" in curves[S]:  # paired success differences (the same MDPs)
            thr = cfg.success_threshold
            hits = {
                n: (torch.where(~c["diverged"], c["average_reward"][-1], 0.0) > thr).double()
                for n, c in curves[S].items()
            }
            for name, hit in hits.items():
                diff = hit - hits["kakade_ntd"]
                se = diff.std().item() / math.sqrt(diff.numel()) if diff.numel() > 1 else 0.0
                summary["success_diff_vs_kakade_ntd"].setdefault(key, {})[name] = [
                    diff.mean().item(),
                    se,
                ]
    summary["total_wall_time_s"] = round(time.perf_counter() - t0, 1)
    header = [
        "n_states", "algorithm", "step", "mean_R", "std_R", "success_rate", "n_diverged",
        "lsd_error_median",
    ]  # fmt: skip
    write_csv(out_dir / "model_free_nsg.csv", header, rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, curves, summary, out_dir / "model_free_nsg.png")
    return summary


def _plot(cfg: ModelFreeNSGConfig, curves: dict, summary: dict, path: Path) -> None:
    plt = pyplot()

    n = len(cfg.n_states)
    fig, axes = plt.subplots(1, n + 2, figsize=(4.2 * (n + 2), 3.8), squeeze=False)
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
    axes[0][0].legend(fontsize=6)
    ax = axes[0][n]
    for name in cfg.algorithms:
        rates = [summary["success_rate"][str(S)][name] for S in cfg.n_states]
        ses = [summary["success_se"][str(S)][name] for S in cfg.n_states]
        ax.errorbar(cfg.n_states, rates, yerr=ses, marker="o", capsize=3, label=ALGORITHMS[name])
    ax.set_xlabel("|S|")
    ax.set_ylabel(f"success rate (R(θ_T) > {cfg.success_threshold}) ± s.e.")
    ax.set_ylim(-0.02, 1.02)
    ax = axes[0][n + 1]
    for S in cfg.n_states:
        for name, res in curves[S].items():
            if "lsd_error" in res:
                med = res["lsd_error"].nanmedian(-1).values
                ax.plot(res["step"].numpy(), med.numpy(), label=f"{name} |S|={S}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("median ‖L̂ − ∇ln d‖_d / ‖∇ln d‖_d")
    ax.set_yscale("log")
    if ax.lines:
        ax.legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path)
