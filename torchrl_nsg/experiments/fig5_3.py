"""Figures 5.3–5.5: the random-MDP study of thesis ch. 5.5 (exact-metric learners).

For every |S| in ``sizes`` (thesis: 3, 6, 10, 15, 20, 25, 30, 40), ``n_mdps`` random MDPs of
ch. 5.5.1 (:func:`torchrl_nsg.envs.generators.random_mdp`: random p, r normalized so that
min_θ R = 0 and max_θ R = 1, features ψ(i) ~ N(0, I) and θ0 ~ N(0, I) per MDP; thesis: 900) are
learned by θ := θ + α G(θ)⁺∇R(θ) with the exact direction for each metric G ∈ {F_sa (NSG), F̄_a
(Kakade), I (PG), -H̃ (pseudo-Newton)} (:class:`torchrl_nsg.objectives.ExactMetricLoss`). All
MDPs of one size form one population (a leading batch dim), and every metric sees the same MDPs.

Two protocols (``protocol``; ``compare`` adds others to the figures, side by side):

* ``thesis`` (default) — eq 5.2 as printed: a fixed learning rate α per metric, no line search,
  only the logit bound |θᵀψ| ≤ ``logit_bound``, T = ``thesis_steps`` = 2000. The thesis gives no α;
  α per metric is the argmax of the mean success rate (over ``sweep_sizes``, ``sweep_mdps`` MDPs
  each, drawn with seeds disjoint from the study's) on the grid ``sweep_alphas`` at the same T
  (ties: larger mean final R, then smaller α); ``thesis_lrs`` overrides it per metric. The sweep
  runs with ``saturation`` and its α serve both saturation handlings. The table is ``sweep.csv``.
* ``safeguarded`` — a reading that makes every metric's step comparable: one metric length
  ‖Δθ‖_G = ``safeguarded_lr`` = 0.3 for all metrics (Δθ = ε G⁺∇R / ‖G⁺∇R‖_G), T =
  ``safeguarded_steps`` = 300, and the monotone line search of :class:`ExactMetricLoss`
  (halves a step that would lower R). ε and T were chosen by the ε × T sweep
  (``run_length_sweep``; |S| ∈ {10, 30}, 100 MDPs, ε ∈ {0.03, 0.1, 0.3, 1}, T ∈ {30, 100, 300}:
  the success rate averaged over sizes and metrics is largest at ε = 0.3, T = 300).

Saturated logits (``saturation``, see :class:`ExactMetricLoss`): ``project`` (default) projects a
step at the logit bound, a state at the bound keeps its gradient; ``clip`` lets θ move and clips
the logit with zero derivative beyond the bound, so a logit that steps past it stays there. The
thesis states neither; under a fixed α they differ (the default variants report both).

* **Success** — R(θ_T) > 0.95 (ch. 5.5.2; R is normalized to [0, 1]); standard errors are
  binomial, √(p(1-p)/N). The NSG − Kakade difference is paired (the same MDPs): per size the mean
  of 1{NSG succeeds} − 1{Kakade succeeds} and its standard error; its trend over |S| is the
  least-squares slope with the standard error propagated from the sizes' standard errors.
* **Plateau extent** — PE = Σ_{t=1}^{T-1} |R(θ_{t+1}) − 2R(θ_t) + R(θ_{t−1})| of the recorded
  curve (every step), :func:`torchrl_nsg.populations.plateau_extent`.
* **Fig 5.3** — "six episodes on (p_k, r_k, ψ_k,1) and (p_k, r_k, ψ_k,2)" at |S| = 30: one MDP
  (p, r), ``example_features`` feature sets ψ, ``example_theta0`` initial θ0 per feature set,
  under ``protocol``.

Writes ``fig5_3.png`` (example learning curves), ``fig5_4.png`` (success rate and the paired
NSG − Kakade difference per |S|, one column per variant), ``fig5_5.png`` (mean PE per |S|),
``fig5_4_5.csv`` (the tables), ``fig5_3.csv`` (the example curves), ``sweep.csv`` and
``summary.json``. Each finished population (a study cell: variant × |S| × metric; a sweep cell:
|S| × metric) is kept in ``cache_dir`` (``cells/`` of the run directory): a killed run resumes
at the population it was in, and runs that share one ``cache_dir`` share their populations, so
the variants can be run as separate jobs (``compare=[]``, one ``protocol``/``saturation`` each)
and a last run with every variant only reads them and draws the figures.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_nsg._io import canonical_json, config_hash, load_or_compute
from torchrl_nsg._validation import (
    check_choice,
    check_in_range,
    check_int,
    check_ints,
    check_list,
    check_path,
    check_positive,
)
from torchrl_nsg.envs.generators import random_mdp
from torchrl_nsg.experiments._common import driver, pyplot, save_figure, write_csv, write_json
from torchrl_nsg.objectives.exact_metric import METRICS, SATURATIONS
from torchrl_nsg.populations import exact_metric_curves as learn
from torchrl_nsg.populations import plateau_extent, success_and_pe, weighted_slope

__all__ = ["PROTOCOLS", "Fig53Config", "choose_alphas", "learn_cached", "run"]

#: plot labels, thesis order
LABELS = {"nsg": "NSG (F_sa)", "kakade": "Kakade (F_a)", "identity": "PG (I)", "newton": "Newton"}
PROTOCOLS = ("thesis", "safeguarded")


def parse_variant(name: str, default_saturation: str) -> tuple[str, str]:
    """``"thesis"``, ``"thesis/clip"``, ... -> ``(protocol, saturation)``."""
    protocol, _, saturation = name.partition("/")
    return protocol, saturation or default_saturation


@dataclass
class Fig53Config:
    """Sizes, population, metrics, the protocols and the sweeps (defaults: thesis scale; see
    the module docstring)."""

    sizes: list[int] = field(default_factory=lambda: [3, 6, 10, 15, 20, 25, 30, 40])
    n_mdps: int = 900
    metrics: list[str] = field(default_factory=lambda: ["nsg", "kakade", "identity", "newton"])
    protocol: str = "thesis"
    saturation: str = "project"
    #: further variants ``protocol`` or ``protocol/saturation`` run and shown side by side
    compare: list[str] = field(default_factory=lambda: ["safeguarded", "thesis/clip"])
    thesis_steps: int = 2000
    #: fixed α per metric for the thesis protocol; ``None``: the sweep's choice
    thesis_lrs: dict[str, float | None] = field(
        default_factory=lambda: dict.fromkeys(("nsg", "kakade", "identity", "newton"))
    )
    safeguarded_steps: int = 300
    safeguarded_lr: float = 0.3
    success_threshold: float = 0.95
    logit_bound: float = 50.0
    seed: int = 0
    threads: int = 1
    run_study: bool = True
    # fig 5.3
    example_size: int = 30
    example_features: int = 2
    example_theta0: int = 3
    # α sweep of the thesis protocol (MDP seeds disjoint from the study's)
    run_sweep: bool = True
    sweep_sizes: list[int] = field(default_factory=lambda: [10, 30])
    sweep_mdps: int = 100
    sweep_alphas: list[float] = field(
        default_factory=lambda: [0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0]
    )
    # ε × T sweep of the safeguarded protocol's shared metric length
    run_length_sweep: bool = False
    sweep_lrs: list[float] = field(default_factory=lambda: [0.03, 0.1, 0.3, 1.0])
    sweep_steps: list[int] = field(default_factory=lambda: [30, 100, 300])
    plot: bool = True
    #: where each finished (variant, |S|, metric) population and sweep population is kept
    #: (relative paths are under the run directory); a rerun, or another run pointed at the
    #: same directory, reads a finished population instead of learning it again. ``None``: no
    #: cache
    cache_dir: str | None = "cells"

    def __post_init__(self) -> None:
        for name, low in (("sizes", 2), ("sweep_sizes", 2), ("sweep_steps", 1)):
            check_list(name, getattr(self, name), item=lambda n, v, low=low: check_int(n, v, low))
        check_ints(self, 1, "n_mdps", "thesis_steps", "safeguarded_steps", "sweep_mdps")
        check_ints(self, 1, "example_features", "example_theta0")
        check_int("example_size", self.example_size, 2)
        check_list("metrics", self.metrics, among=METRICS)
        check_choice("protocol", self.protocol, PROTOCOLS)
        check_choice("saturation", self.saturation, SATURATIONS)
        for i, v in enumerate(self.compare):
            prot, sat = parse_variant(str(v), self.saturation)
            if prot not in PROTOCOLS or sat not in SATURATIONS:
                raise ValueError(
                    f"compare[{i}]: must be 'protocol' or 'protocol/saturation' with protocol in "
                    f"{list(PROTOCOLS)} and saturation in {list(SATURATIONS)}, got {v!r}"
                )
        for k, v in self.thesis_lrs.items():
            check_choice("thesis_lrs", k, METRICS)
            if v is not None:
                check_positive(f"thesis_lrs.{k}", v)
        check_positive("safeguarded_lr", self.safeguarded_lr)
        check_positive("logit_bound", self.logit_bound)
        check_in_range(
            "success_threshold", self.success_threshold, 0.0, 1.0, low_inclusive=False,
            high_inclusive=False,
        )  # fmt: skip
        for name in ("sweep_alphas", "sweep_lrs"):
            check_list(name, getattr(self, name), item=check_positive)
        check_int("threads", self.threads, 0)
        check_path("cache_dir", self.cache_dir, allow_none=True)

    def variants(self) -> list[str]:
        """The primary variant first, then ``compare`` (duplicates dropped)."""
        out = [f"{self.protocol}/{self.saturation}"]
        for v in self.compare:
            prot, sat = parse_variant(str(v), self.saturation)
            if f"{prot}/{sat}" not in out:
                out.append(f"{prot}/{sat}")
        return out


def _tensors(mdp) -> tuple[torch.Tensor, ...]:
    return mdp.P, mdp.R, mdp.features, mdp.theta0


def _mdps(S: int, N: int, seed: int):
    return random_mdp(S, batch_shape=(N,), generator=torch.Generator().manual_seed(seed))


#: bump when a change to the learners changes the numbers a cached population holds
CELL_FORMAT = 1


def _cell_path(cache: Path, key: dict) -> Path:
    return cache / f"{key['kind']}_S{key['n_states']}_{key['metric']}_{config_hash(key)}.pt"


def learn_cached(
    cache: Path | None, key: dict, *args, **kwargs
) -> tuple[torch.Tensor, torch.Tensor, dict[str, float], bool]:
    """:func:`learn` through the population cache: ``(final R(θ_T) [N], PE [N], info,
    from_cache)``. ``key`` names everything the population's numbers depend on (size, MDP seed,
    metric, step sizes, horizon, protocol keywords; plus :data:`CELL_FORMAT`); a cached file
    is used only when its stored key equals ``key``, so a cell belongs to one configuration. The
    file is written atomically after the population finishes (a killed run loses at most the
    population in progress)."""
    key = {**key, "format": CELL_FORMAT}

    def compute() -> dict:
        curve, info = learn(*args, **kwargs)
        return {"final": curve[-1].clone(), "pe": plateau_extent(curve), "info": info}

    if cache is None:
        value, cached = compute(), False
    else:
        value, cached = load_or_compute(_cell_path(cache, key), canonical_json(key), compute)
    return value["final"], value["pe"], dict(value["info"]), cached


def _protocol_kwargs(cfg: Fig53Config, protocol: str, saturation: str) -> dict:
    """``learn`` keywords of a protocol (with the logit bound; all part of a cell's key)."""
    if protocol == "thesis":
        kw = {"step_rule": "fixed", "monotone": False, "saturation": saturation}
    else:
        kw = {"step_rule": "metric_length", "monotone": True, "saturation": saturation}
    return {**kw, "logit_bound": cfg.logit_bound}


def _steps(cfg: Fig53Config, protocol: str) -> int:
    return cfg.thesis_steps if protocol == "thesis" else cfg.safeguarded_steps


def sweep_alphas(
    cfg: Fig53Config, cache: Path | None = None
) -> tuple[list[dict], dict[str, float]]:
    """Thesis protocol's α grid: for each sweep size and metric one population of
    ``len(sweep_alphas) × sweep_mdps`` learners (every α on the same MDPs, seeds disjoint from
    the study's), T = ``thesis_steps``, each population through the ``cache``
    (:func:`learn_cached`). Returns the rows and the wall time per ``"|S|/metric"``."""
    rows, walls = [], {}
    T = cfg.thesis_steps
    K, M = len(cfg.sweep_alphas), cfg.sweep_mdps
    lrs = torch.tensor(cfg.sweep_alphas, dtype=torch.float64)
    kw = _protocol_kwargs(cfg, "thesis", cfg.saturation)
    for S in cfg.sweep_sizes:
        seed = _sweep_seed(cfg, S)
        mdp = _mdps(S, M, seed).repeat(K)
        for metric in cfg.metrics:
            key = {"kind": "sweep", "n_states": S, "n_mdps": M, "mdp_seed": seed, "metric": metric}
            key |= {"lr": cfg.sweep_alphas, "steps": T, **kw}
            lr = lrs.repeat_interleave(M)
            final, pe, info, _ = learn_cached(cache, key, *_tensors(mdp), metric, lr, T, **kw)
            walls[f"{S}/{metric}"] = info["wall_time_s"]
            final, pe = final.reshape(K, M), pe.reshape(K, M)
            for k, a in enumerate(cfg.sweep_alphas):
                s = success_and_pe(final[k], pe[k], cfg.success_threshold)
                rows.append(
                    {"protocol": "thesis", "n_states": S, "metric": metric, "lr": a, "steps": T} | s
                )
    return rows, walls


def _sweep_seed(cfg: Fig53Config, S: int) -> int:
    return 10_000 + 1000 * cfg.seed + S  # not the study's MDPs


def choose_alphas(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per metric, the α with the largest success rate averaged over the sweep sizes (ties:
    larger mean final R, then smaller α) -> ``{metric: {"lr", "mean_success",
    "mean_final_reward"}}``."""
    acc: dict[str, dict[float, list[tuple[float, float]]]] = {}
    for r in rows:
        acc.setdefault(r["metric"], {}).setdefault(r["lr"], []).append(
            (r["success_rate"], r["final_reward_mean"])
        )
    out = {}
    for metric, by_lr in acc.items():
        scored = []
        for lr, vals in by_lr.items():
            succ = sum(v[0] for v in vals) / len(vals)
            fin = sum(v[1] for v in vals) / len(vals)
            scored.append((round(succ, 12), round(fin, 12), -lr, succ, fin))
        best = max(scored)
        out[metric] = {"lr": -best[2], "mean_success": best[3], "mean_final_reward": best[4]}
    return out


def sweep(cfg: Fig53Config) -> tuple[list[dict], dict[str, float]]:
    """Safeguarded protocol's ε × T grid: for each sweep size and metric one population of
    ``len(sweep_lrs) × sweep_mdps`` learners (every ε on the same MDPs), run for max(sweep_steps)
    steps; success and PE are read at each T of ``sweep_steps`` from the same curves (a shorter
    run is a prefix of a longer one). Returns the rows and the wall time per ``"|S|/metric"``."""
    rows, walls = [], {}
    T, K, M = max(cfg.sweep_steps), len(cfg.sweep_lrs), cfg.sweep_mdps
    lrs = torch.tensor(cfg.sweep_lrs, dtype=torch.float64).repeat_interleave(M)
    kw = _protocol_kwargs(cfg, "safeguarded", cfg.saturation)
    for S in cfg.sweep_sizes:
        mdp = _mdps(S, M, _sweep_seed(cfg, S)).repeat(K)
        for metric in cfg.metrics:
            curve, info = learn(*_tensors(mdp), metric, lrs, T, **kw)
            walls[f"{S}/{metric}"] = info["wall_time_s"]
            curve = curve.reshape(T + 1, K, M)
            for k, lr in enumerate(cfg.sweep_lrs):
                for horizon in sorted(cfg.sweep_steps):
                    c = curve[: horizon + 1, k]
                    s = success_and_pe(c[-1], plateau_extent(c), cfg.success_threshold)
                    row = {"protocol": "safeguarded", "n_states": S, "metric": metric, "lr": lr}
                    rows.append(row | {"steps": horizon} | s)
    return rows, walls


def _sweep_choice(rows: list[dict], metrics: list[str]) -> dict:
    """Per (ε, T): the success rate averaged over sizes and metrics, and its minimum over
    metrics; the grid point with the largest mean (ties: smaller T, then smaller ε)."""
    table: dict[tuple[float, int], list[float]] = {}
    per_metric: dict[tuple[float, int], dict[str, list[float]]] = {}
    for r in rows:
        key = (r["lr"], r["steps"])
        table.setdefault(key, []).append(r["success_rate"])
        per_metric.setdefault(key, {}).setdefault(r["metric"], []).append(r["success_rate"])
    scored = []
    for key, vals in table.items():
        mins = min(sum(v) / len(v) for v in per_metric[key].values())
        scored.append((sum(vals) / len(vals), mins, key))
    best = max(scored, key=lambda x: (round(x[0], 6), -x[2][1], -x[2][0]))
    return {
        "mean_success_by_lr_steps": {
            f"lr={k[0]:g},T={k[1]}": m for m, _, k in sorted(scored, key=lambda x: x[2])
        },
        "min_over_metrics_by_lr_steps": {
            f"lr={k[0]:g},T={k[1]}": mn for _, mn, k in sorted(scored, key=lambda x: x[2])
        },
        "best": {"lr": best[2][0], "steps": best[2][1], "mean_success": best[0]},
    }


def _lrs(cfg: Fig53Config, protocol: str, chosen: dict[str, float]) -> dict[str, float]:
    """Step size per metric of a protocol (thesis: ``thesis_lrs``, else the sweep's choice)."""
    if protocol == "safeguarded":
        return {m: cfg.safeguarded_lr for m in cfg.metrics}
    out = {}
    for m in cfg.metrics:
        if cfg.thesis_lrs.get(m) is not None:
            out[m] = float(cfg.thesis_lrs[m])
        elif m in chosen:
            out[m] = float(chosen[m])
        else:
            raise ValueError(
                f"thesis_lrs: no α for metric {m!r}; give thesis_lrs.{m} or set run_sweep=true"
            )
    return out


def study(
    cfg: Fig53Config,
    protocol: str,
    saturation: str,
    lrs: dict[str, float],
    cache: Path | None = None,
) -> tuple[dict, dict]:
    """Success rate and PE per (|S|, metric) under one protocol, and the paired NSG − Kakade
    success difference per |S|: ``(table, timing)``; each population goes through the
    ``cache`` (:func:`learn_cached`; ``timing`` is the learning time, also of a cached one,
    and ``table[S][metric]["from_cache"]`` says which)."""
    table: dict = {}
    timing: dict = {}
    kw = _protocol_kwargs(cfg, protocol, saturation)
    T = _steps(cfg, protocol)
    for S in cfg.sizes:
        seed = 1000 * cfg.seed + S
        mdp = _mdps(S, cfg.n_mdps, seed)
        table[S], timing[S] = {}, {}
        ok = {}
        for metric in cfg.metrics:
            key = {"kind": "study", "n_states": S, "n_mdps": cfg.n_mdps, "mdp_seed": seed}
            key |= {"metric": metric, "lr": lrs[metric], "steps": T}
            key |= kw
            lr = lrs[metric]
            final, pe, info, cached = learn_cached(cache, key, *_tensors(mdp), metric, lr, T, **kw)
            table[S][metric] = {
                **success_and_pe(final, pe, cfg.success_threshold),
                **info,
                "lr": lrs[metric],
                "from_cache": cached,
            }
            timing[S][metric] = info["wall_time_s"]
            ok[metric] = (final > cfg.success_threshold).double()
        if "nsg" in ok and "kakade" in ok:
            diff = ok["nsg"] - ok["kakade"]
            N = diff.numel()
            table[S]["nsg_minus_kakade_success"] = diff.mean().item()
            table[S]["nsg_minus_kakade_se"] = diff.std().item() / math.sqrt(N) if N > 1 else 0.0
    return table, timing


def examples(cfg: Fig53Config, lrs: dict[str, float]) -> dict[str, torch.Tensor]:
    """Fig 5.3: one MDP (p, r) of ``example_size`` states, ``example_features`` feature sets and
    ``example_theta0`` θ0 each -> curves ``[steps + 1, F·K]`` per metric (primary protocol)."""
    S, F, K = cfg.example_size, cfg.example_features, cfg.example_theta0
    g = torch.Generator().manual_seed(20_000 + cfg.seed)
    mdp = random_mdp(S, generator=g)
    feats = torch.randn(F, S, S, generator=g, dtype=torch.float64)
    theta0 = torch.randn(F, K, S, generator=g, dtype=torch.float64)
    N = F * K
    P = mdp.P.expand(N, *mdp.P.shape)
    R = mdp.R.expand(N, *mdp.R.shape)
    phi = feats.unsqueeze(1).expand(F, K, S, S).reshape(N, S, S)
    kw = _protocol_kwargs(cfg, cfg.protocol, cfg.saturation)
    out = {}
    for metric in cfg.metrics:
        T = _steps(cfg, cfg.protocol)
        out[metric] = learn(P, R, phi, theta0.reshape(N, S), metric, lrs[metric], T, **kw)[0]
    return out


_SWEEP_KEYS = [
    "protocol",
    "n_states",
    "metric",
    "lr",
    "steps",
    "success_rate",
    "success_se",
    "pe_mean",
    "pe_se",
    "final_reward_mean",
]


#: the formats of the statistics columns of ``fig5_4_5.csv``
_TABLE_FORMATS = {
    "success_rate": ".6g",
    "success_se": ".4g",
    "pe_mean": ".6g",
    "pe_se": ".4g",
    "final_reward_mean": ".6g",
}


@driver(lambda cfg: cfg.threads or None)
def run(cfg: Fig53Config, out_dir: Path) -> dict:
    """Run the sweeps, the study under every variant and the fig 5.3 examples; write the
    outputs; return the summary. Runs with ``cfg.threads`` torch threads (0: torch's
    default), restored after."""
    variants = cfg.variants()
    summary: dict = {
        "protocol": cfg.protocol,
        "saturation": cfg.saturation,
        "variants": {},
        "steps": _steps(cfg, cfg.protocol),
        "n_mdps": cfg.n_mdps,
        "threads": torch.get_num_threads(),
    }
    t_all = time.perf_counter()
    cache = None if cfg.cache_dir is None else out_dir / cfg.cache_dir
    sweep_rows: list[dict] = []
    chosen: dict[str, float] = {}
    needs_alpha = any(v.startswith("thesis/") for v in variants) and any(
        cfg.thesis_lrs.get(m) is None for m in cfg.metrics
    )
    if cfg.run_sweep and needs_alpha:
        t0 = time.perf_counter()
        rows, walls = sweep_alphas(cfg, cache)
        sweep_rows += rows
        choice = choose_alphas(rows)
        chosen = {m: v["lr"] for m, v in choice.items()}
        summary["sweep"] = {
            "sizes": cfg.sweep_sizes,
            "n_mdps": cfg.sweep_mdps,
            "alphas": cfg.sweep_alphas,
            "steps": cfg.thesis_steps,
            "saturation": cfg.saturation,
            "choice": choice,
            "wall_time_by_size_metric_s": walls,
            "wall_time_s": time.perf_counter() - t0,
        }
    if cfg.run_length_sweep:
        t0 = time.perf_counter()
        rows, walls = sweep(cfg)
        sweep_rows += rows
        summary["length_sweep"] = {
            "sizes": cfg.sweep_sizes,
            "n_mdps": cfg.sweep_mdps,
            **_sweep_choice(rows, cfg.metrics),
            "wall_time_by_size_metric_s": walls,
            "wall_time_s": time.perf_counter() - t0,
        }
    if sweep_rows:
        write_csv(
            out_dir / "sweep.csv",
            _SWEEP_KEYS,
            [
                [r[k] if not isinstance(r[k], float) else f"{r[k]:.6g}" for k in _SWEEP_KEYS]
                for r in sweep_rows
            ],
        )
    if cfg.run_study:
        tables = {}
        for v in variants:
            protocol, saturation = v.split("/")
            lrs = _lrs(cfg, protocol, chosen)
            t0 = time.perf_counter()
            table, timing = study(cfg, protocol, saturation, lrs, cache)
            tables[v] = table
            entry: dict = {
                "protocol": protocol,
                "saturation": saturation,
                "steps": _steps(cfg, protocol),
                "lr": lrs,
                "study": {str(S): t for S, t in table.items()},
                "run_time_s": time.perf_counter() - t0,
                "wall_time_s": sum(sum(t.values()) for t in timing.values()),
                "wall_time_by_size_s": {str(S): sum(t.values()) for S, t in timing.items()},
            }
            if "nsg" in cfg.metrics and "kakade" in cfg.metrics and len(cfg.sizes) > 1:
                slope, se = weighted_slope(
                    [float(S) for S in cfg.sizes],
                    [table[S]["nsg_minus_kakade_success"] for S in cfg.sizes],
                    [table[S]["nsg_minus_kakade_se"] for S in cfg.sizes],
                )
                entry["nsg_minus_kakade_success_slope_per_state"] = slope
                entry["nsg_minus_kakade_success_slope_se"] = se
            summary["variants"][v] = entry
        primary = summary["variants"][variants[0]]
        summary["study"] = primary["study"]
        summary["lr"] = primary["lr"]
        summary["study_wall_time_s"] = sum(e["wall_time_s"] for e in summary["variants"].values())
        rows = []
        for v, table in tables.items():
            for S in cfg.sizes:
                for m in cfg.metrics:
                    r = table[S][m]
                    rows.append(
                        [v, S, m, f"{r['lr']:g}", summary["variants"][v]["steps"]]
                        + [format(r[k], f) for k, f in _TABLE_FORMATS.items()]
                        + [r["rejected_steps"], r["diverged"], f"{r['wall_time_s']:.3f}"]
                    )
        write_csv(
            out_dir / "fig5_4_5.csv",
            ["variant", *_SWEEP_KEYS[1:], "rejected_steps", "diverged", "wall_time_s"],
            rows,
        )
        ex = examples(cfg, primary["lr"])
        write_csv(
            out_dir / "fig5_3.csv",
            ["metric", "episode", "step", "average_reward"],
            [
                [m, e, t, f"{curve[t, e]:.8g}"]
                for m, curve in ex.items()
                for e in range(curve.shape[1])
                for t in range(curve.shape[0])
            ],
        )
        summary["examples_final_reward"] = {m: c[-1].tolist() for m, c in ex.items()}
        if cfg.plot:
            _plot(cfg, summary, tables, ex, out_dir)
    summary["total_wall_time_s"] = time.perf_counter() - t_all
    write_json(out_dir / "summary.json", summary)
    return summary


def _variant_title(summary: dict, v: str) -> str:
    e = summary["variants"][v]
    if e["protocol"] == "thesis":
        lr = ", ".join(f"{k}={a:g}" for k, a in e["lr"].items())
        return f"thesis ({e['saturation']}): fixed α ({lr}), T = {e['steps']}"
    lr = next(iter(e["lr"].values()))
    return f"safeguarded ({e['saturation']}): ‖Δθ‖_G = {lr:g}, line search, T = {e['steps']}"


def _per_size(ax, cfg: Fig53Config, table: dict, key: str, se: str) -> None:
    """One line per metric of ``table[S][metric][key]`` over the sizes, ± ``se``."""
    for m in cfg.metrics:
        ys = [table[S][m][key] for S in cfg.sizes]
        es = [table[S][m][se] for S in cfg.sizes]
        ax.errorbar(cfg.sizes, ys, yerr=es, marker="o", capsize=3, label=LABELS.get(m, m))


def _plot(cfg: Fig53Config, summary: dict, tables: dict, ex: dict, out_dir: Path) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, len(ex), figsize=(4 * len(ex), 3.4), squeeze=False)
    for ax, (m, curve) in zip(axes[0], ex.items(), strict=True):
        ax.plot(curve.numpy())
        ax.set_title(LABELS.get(m, m))
        ax.set_xlabel("step t")
        ax.set_xscale("symlog", linthresh=10)
        ax.set_xlim(left=0)
        ax.set_ylim(-0.02, 1.02)
    axes[0][0].set_ylabel(r"$R(\theta_t)$")
    fig.suptitle(
        f"fig 5.3: |S| = {cfg.example_size}, {cfg.example_features} feature sets × "
        f"{cfg.example_theta0} θ0, {cfg.protocol} protocol"
    )
    fig.tight_layout()
    save_figure(fig, out_dir / "fig5_3.png")
    V = len(tables)
    paired = "nsg" in cfg.metrics and "kakade" in cfg.metrics
    rows = 2 if paired else 1
    fig, axes = plt.subplots(rows, V, figsize=(5.2 * V, 3.8 * rows), squeeze=False)
    for j, (v, table) in enumerate(tables.items()):
        ax = axes[0][j]
        _per_size(ax, cfg, table, "success_rate", "success_se")
        ax.set_xlabel("|S|")
        ax.set_ylabel(f"success rate (R(θ_T) > {cfg.success_threshold})")
        ax.set_title(_variant_title(summary, v), fontsize=8)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=8)
        if paired:
            ax = axes[1][j]
            ys = [table[S]["nsg_minus_kakade_success"] for S in cfg.sizes]
            es = [table[S]["nsg_minus_kakade_se"] for S in cfg.sizes]
            ax.errorbar(cfg.sizes, ys, yerr=es, marker="o", capsize=3, color="k")
            e = summary["variants"][v]
            if "nsg_minus_kakade_success_slope_per_state" in e:
                b, se = (
                    e["nsg_minus_kakade_success_slope_per_state"],
                    e["nsg_minus_kakade_success_slope_se"],
                )
                mx = sum(cfg.sizes) / len(cfg.sizes)
                my = sum(ys) / len(ys)
                xs = [min(cfg.sizes), max(cfg.sizes)]
                ax.plot(
                    xs,
                    [my + b * (x - mx) for x in xs],
                    "--",
                    color="tab:red",
                    label=f"trend {b * 10:+.3f} ± {se * 10:.3f} per 10 states",
                )
                ax.legend(fontsize=8)
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.set_xlabel("|S|")
            ax.set_ylabel("paired success NSG − Kakade")
    fig.suptitle(f"fig 5.4: {cfg.n_mdps} MDPs per size (± standard errors)")
    fig.tight_layout()
    save_figure(fig, out_dir / "fig5_4.png")
    fig, axes = plt.subplots(1, V, figsize=(5.2 * V, 3.8), squeeze=False)
    for j, (v, table) in enumerate(tables.items()):
        ax = axes[0][j]
        _per_size(ax, cfg, table, "pe_mean", "pe_se")
        ax.set_xlabel("|S|")
        ax.set_ylabel("mean plateau extent PE")
        ax.set_title(_variant_title(summary, v), fontsize=8)
        ax.legend(fontsize=8)
    fig.suptitle(f"fig 5.5: {cfg.n_mdps} MDPs per size (± standard errors)")
    fig.tight_layout()
    save_figure(fig, out_dir / "fig5_5.png")
