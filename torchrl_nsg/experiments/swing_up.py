"""Pendulum swing-up experiments (thesis §3.2.5, §3.3.3, §3.4.3): figs 3.7, 3.8, 3.11, 3.13–3.15.

One runner serves every pendulum figure: each entry of ``algos`` (NTD, extended NTD, extended
NTD*, NAC or Kimura's AC, with its RBF grid and meta-parameters) trains a population of ``runs``
independent learners — policy ``theta [runs, d]``, a batch of ``runs`` pendulums
(:class:`~torchrl_nsg.envs.PendulumSwingUpEnv`), critics per learner — for ``episodes`` episodes
of 20 s (1000 control steps), with per-step updates (slices of T = 1, as Table 3.1), through
:func:`~torchrl_nsg.episodic.run_episodes`.

**Protocol, as the thesis states it.** Policy :class:`~torchrl_nsg.modules.GaussianMLPPolicy`
(fig 3.6b, 10 hidden units, θ_i ~ U[−.5, .5] per run); value critic TD(λ_v) on a normalized RBF
network (:class:`~torchrl_nsg.modules.NormalizedRBF`, grid ``rbf``), v = 0 initially. The first
``warmup_episodes`` (100) episodes update the critics only. NTD's α_w = α̃_w / E{‖ψ‖}, E‖ψ‖ a
running mean over a ten-episode exponential window (``norm_window_episodes``). NAC solves and
updates only at episode ends (Peters' angle criterion ε = ``angle``). Table 3.4's
meta-parameters are the defaults of each figure's config (``conf/fig3_*.yaml``; its "λ" column
and the 5×5 figures' rows: docs/design.md, *Lambda columns*, *Pendulum readings*). Episode ends
are truncations: the losses reset their traces there and bootstrap from V̂ of the last state.
Where the thesis is silent the readings are fields defaulting to the ones taken
(docs/design.md, *Pendulum readings*).

**Divergence** (fig 3.8 reports divergence rates; :data:`DIVERGENCE_CRITERION`). A learner
whose θ is not finite or exceeds ``theta_limit`` after a policy step, or whose direction is not
finite, gets its last good θ back and is never updated again (its pendulum keeps swinging); its
episodes from then on are left out of the averages ("Figure 3.8 does not use the results of the
episodes where the parameters diverged"). The other learners are unaffected.

**Sweeps as populations.** Settings that differ only in per-learner hyper-parameters
(:data:`SWEEPABLE`) train as one population of ``settings × runs`` learners (fig 3.8's four λ_w
cost about as much as one); run i starts from the same θ0 in every setting. ``wall_time_s`` is
the training time of the whole population (summed over the processes that resumed it).

**Hidden units** (§3.4, figs 3.13–3.15): with ``adjust_hidden`` the policy has ``max_hidden``
slots and :class:`~torchrl_nsg.modules.HiddenUnitAdjuster` (Algorithm 3) runs on extended NTD's
|B̂(s_t)| after the warm-up, calling ``add_hidden_unit`` per learner.

**Checkpoints** (docs/design.md, *Outputs and run directories*): every ``checkpoint_every``
episodes each population's whole state goes to ``<checkpoint_dir>/<name>.pt``, bound to
:func:`setting_hash` (the protocol and the settings trained together), so one figure can be
split across processes that train disjoint settings::

    python trainers/fig3_11.py '~algos.NAC' '~algos.AC' checkpoint_dir=/abs/ckpt hydra.run.dir=A
    python trainers/fig3_11.py '~algos.extended_NTD' '~algos.extended_NTD_star' '~algos.NTD' \
        checkpoint_dir=/abs/ckpt hydra.run.dir=B
    python trainers/fig3_11.py checkpoint_dir=/abs/ckpt     # trains nothing: reads, plots

**Swing up and hold** (our definition; the thesis shows curves, not a success count). A run
*holds* in an episode when the pendulum ends it upright, |x| < ``hold_angle`` (π/4), and has
stayed so without interruption for at least the last ``hold_seconds`` (5 s); a rotating
pendulum passes the bottom every turn, so the rotating plateau never holds. A run *has obtained
the swing-up policy* when it is live and holds in at least half of the last ``tail`` episodes.

**Speed.** The env is built with ``validate=False`` (every torque comes from a finite, bounded
θ); ``compile_env`` runs its RK4 step as one compiled kernel (equal to the eager step to
rounding). ``compile`` runs each episode as run_online's compiled chunks of :data:`CHUNK` steps
(:mod:`torchrl_nsg._compiled`): other random draws (a chunk's action noise is drawn up front),
so it is part of the checkpoints' hash and does not reproduce an eager run's numbers. Compiled:
the NTD family and Kimura's AC, and Algorithm 3 when its blocks end on chunk ends (``k`` a
multiple of :data:`CHUNK`, and the episode's steps too: ĉ is summed in the graph, the decision
runs between chunks; otherwise that setting runs eagerly); NAC's per-episode solve runs its
chunks eagerly (with a warning). bench/bench_pendulum.py measures both.

**Outputs** (``run``): ``<figure>.png`` (average reward per episode, rotations per episode and,
when relevant, hidden units and ĉ(π)), ``<figure>.csv`` (per setting and episode: mean/std of the
episode's average reward over the live runs, mean rotations, live runs, mean hidden units, mean
ĉ, the fraction of live runs that hold, the stability diagnostics) and ``summary.json`` (final
average reward over the last ``tail`` episodes — the live runs' mean and the median run —,
rotations, hold fraction, runs that obtained the swing-up policy, divergence rate, hidden units,
the stability options and diagnostics, wall time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import torch

from torchrl_nsg._validation import (
    check_in_range,
    check_int,
    check_path,
    check_positive,
)
from torchrl_nsg.config import StabilityConfig
from torchrl_nsg.envs import PendulumSwingUpEnv
from torchrl_nsg.episodic import (
    EpisodeStats,
    diagnostics_summary,
    live_mean,
    live_median,
    live_std,
    median_run,
    nanmean,
    run_episodes,
)
from torchrl_nsg.experiments._common import (
    driver,
    pyplot,
    run_hash,
    save_figure,
    write_csv,
    write_json,
)
from torchrl_nsg.modules import (
    GaussianMLPPolicy,
    HiddenUnitAdjuster,
    NormalizedRBF,
    TDLambdaValueCritic,
)
from torchrl_nsg.objectives import (
    DEFAULT_NAC_MAX_PENDING,
    build_loss,
)
from torchrl_nsg.populations import per_setting, split_settings

__all__ = [
    "ALGOS",
    "SWEEPABLE",
    "PendulumAlgoConfig",
    "PendulumConfig",
    "build_population",
    "group_settings",
    "run",
    "train_setting",
]

#: the figure's algorithms -> the registry's names (:mod:`torchrl_nsg.objectives.registry`;
#: extended NTD* is extended NTD with the analytic b2)
ALGOS = {
    "ntd": "ntd",
    "extended_ntd": "extended_ntd",
    "extended_ntd_star": "extended_ntd",
    "nac": "nac",
    "kimura_ac": "kimura_ac",
}


@dataclass
class PendulumAlgoConfig(StabilityConfig):
    """One setting: algorithm, critic features and meta-parameters (Table 3.4's names; its "λ"
    column is ``lam_w``: docs/design.md, *Lambda columns*).

    ``alpha_w`` is NTD's α̃_w (normalized by E‖ψ‖); ``angle`` is NAC's ε in radians (0: update
    at every episode end); ``alpha_b``, ``lam_b`` are extended NTD's; ``k``, ``c_max``,
    ``chi_max``, ``e_max`` Algorithm 3's (with ``adjust_hidden``; ``c_init`` its initial c₋₁,
    ``None``: c_max). ``velocity_scale`` (the
    reward's v_s; ``None``: :attr:`PendulumConfig.velocity_scale`) and ``policy_velocity_scale``
    (ẋ/v_p at the policy's input; ``None``: unscaled; docs/design.md, *Pendulum readings*) are
    per learner, so both readings of one algorithm train as one population. The stability
    options (:class:`~torchrl_nsg.config.StabilityConfig`) bound every LMS-type recursion of the
    setting (NTD's ŵ, extended NTD's B̂, the TD(λ) critic; NAC has none) and the actor's Fisher
    length."""

    algo: str = "ntd"
    rbf: list[int] = field(default_factory=lambda: [15, 15])
    gamma: float = 0.98
    beta: float = 0.99997
    alpha_theta: float = 0.001
    alpha_w: float = 0.005
    alpha_v: float = 0.05
    lam_w: float = 0.0
    lam_v: float = 0.95
    alpha_b: float = 1e-4
    lam_b: float = 0.0
    angle: float = 0.0
    n_hidden: int = 10
    max_hidden: int = 0
    adjust_hidden: bool = False
    k: int = 1000
    c_max: float = 0.05
    chi_max: int = 5
    e_max: int = 20
    c_init: float | None = None
    velocity_scale: float | None = None
    policy_velocity_scale: float | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo: must be one of {list(ALGOS)}, got {self.algo!r}")
        if len(self.rbf) != 2 or any(int(g) != g or g < 2 for g in self.rbf):
            raise ValueError(f"rbf: expected [n_x, n_v], each >= 2, got {self.rbf!r}")
        check_in_range("gamma", self.gamma, 0.0, 1.0, high_inclusive=False)
        check_in_range("beta", self.beta, 0.0, 1.0)
        for name in ("alpha_theta", "alpha_w", "alpha_v", "c_max"):
            check_positive(name, getattr(self, name))
        check_positive("alpha_b", self.alpha_b, allow_zero=True)
        for name in ("lam_w", "lam_v", "lam_b"):
            check_in_range(name, getattr(self, name), 0.0, 1.0)
        check_in_range("angle", self.angle, 0.0, math.pi)
        for name in ("velocity_scale", "policy_velocity_scale", "c_init"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        super().__post_init__()  # the stability options
        if self.max_gain is not None and self.algo == "nac":
            raise ValueError(
                "max_gain: NAC's recursions are least squares (no gain to bound); use "
                "max_fisher_norm, or null"
            )
        for name, low in (("n_hidden", 1), ("max_hidden", 0), ("k", 1), ("chi_max", 1)):
            check_int(name, getattr(self, name), low)
        check_int("e_max", self.e_max, 1)
        if self.max_hidden and self.max_hidden < self.n_hidden:
            raise ValueError(
                f"max_hidden: must be 0 or >= n_hidden ({self.n_hidden}), got {self.max_hidden}"
            )
        if self.adjust_hidden and self.algo not in ("extended_ntd", "extended_ntd_star"):
            raise ValueError(
                "adjust_hidden: Algorithm 3 runs on extended NTD's criterion; algo is "
                f"{self.algo!r}"
            )


@dataclass
class PendulumConfig:
    """A pendulum figure: its settings and the shared protocol (module docstring); the σ map and
    bounds and the start state are the readings of docs/design.md, *Pendulum readings*
    (``sigma_map`` ``"sigmoid"``: σ = σ_min + (σ_max − σ_min)·sig(z), ``"softplus"``: σ = σ_min +
    softplus(z); each episode starts at x₀ = π + U(−a, a), ẋ₀ = U(−b, b) with a =
    ``init_angle_noise``, b = ``init_velocity_noise``)."""

    figure: str = "pendulum"
    #: the figure's settings (no default: a default entry would be merged into every
    #: figure's ``algos`` by Hydra).
    algos: dict[str, PendulumAlgoConfig] = field(default_factory=dict)
    runs: int = 30
    episodes: int = 1000
    warmup_episodes: int = 100
    episode_seconds: float = 20.0
    velocity_scale: float = 50.0 * math.pi
    sigma_min: float = 0.1
    sigma_max: float = 5.0
    sigma_map: str = "sigmoid"
    init_angle_noise: float = 0.0
    init_velocity_noise: float = 0.0
    norm_window_episodes: int = 10
    theta_limit: float = 1e3
    hold_angle: float = math.pi / 4
    hold_seconds: float = 5.0
    compile_env: bool = False
    #: run each episode as run_online's compiled chunks (module docstring, *Speed*).
    compile: bool = False
    tail: int = 50
    seed: int = 0
    checkpoint_every: int = 50
    #: where the populations' checkpoints live, relative to the run directory unless absolute;
    #: not part of the run hash (module docstring, *Checkpoints*).
    checkpoint_dir: str = "checkpoints"
    resume: bool = True
    progress: bool = True
    plot: bool = True

    def __post_init__(self) -> None:
        if not self.figure or not self.figure.replace("_", "").isalnum():
            raise ValueError(f"figure: expected a plain name, got {self.figure!r}")
        if not self.algos:
            raise ValueError("algos: at least one setting is required")
        for name in ("runs", "episodes", "norm_window_episodes", "tail"):
            check_int(name, getattr(self, name), 1)
        for name in ("warmup_episodes", "seed", "checkpoint_every"):
            check_int(name, getattr(self, name), 0)
        for name in ("episode_seconds", "velocity_scale", "sigma_min", "theta_limit"):
            check_positive(name, getattr(self, name))
        if not self.sigma_max > self.sigma_min:  # also refuses NaN
            raise ValueError(
                f"sigma_max: must exceed sigma_min ({self.sigma_min}), got {self.sigma_max!r}"
            )
        check_positive("sigma_max", self.sigma_max)
        if self.sigma_map not in ("sigmoid", "softplus"):
            raise ValueError(f"sigma_map: must be 'sigmoid' or 'softplus', got {self.sigma_map!r}")
        check_in_range("init_angle_noise", self.init_angle_noise, 0.0, math.pi)
        check_positive("init_velocity_noise", self.init_velocity_noise, allow_zero=True)
        check_in_range("hold_angle", self.hold_angle, 0.0, math.pi, low_inclusive=False)
        check_positive("hold_seconds", self.hold_seconds, allow_zero=True)
        check_path("checkpoint_dir", self.checkpoint_dir)
        for name in ("compile_env", "compile"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: must be true or false, got {getattr(self, name)!r}")


#: per-learner fields of every setting: the reward's and the policy input's velocity scales.
_PER_LEARNER = ("velocity_scale", "policy_velocity_scale")
_NTD_FAMILY = ("beta", "alpha_theta", "alpha_w", "lam_w", *_PER_LEARNER)
#: Algorithm 3's level constants (HiddenUnitAdjuster takes them per learner)
_ALG3 = ("c_max", "c_init")
#: fields that may differ between the settings of one population (per-learner values).
SWEEPABLE = {
    "ntd": _NTD_FAMILY,
    "extended_ntd": (*_NTD_FAMILY, *_ALG3),
    "extended_ntd_star": (*_NTD_FAMILY, *_ALG3),
    "kimura_ac": ("alpha_theta", "lam_w", *_PER_LEARNER),
    "nac": _PER_LEARNER,
}


def group_settings(algos: dict[str, PendulumAlgoConfig]) -> list[list[str]]:
    """Settings that differ only in per-learner hyper-parameters (:data:`SWEEPABLE`) train as
    one population (e.g. fig 3.8's four λ_w: 4 × 30 learners at about the cost of 30)."""
    groups: dict[tuple, list[str]] = {}
    for name, a in algos.items():
        fixed = tuple(
            (f, str(getattr(a, f)))
            for f in sorted(a.__dataclass_fields__)
            if f not in SWEEPABLE[a.algo]
        )
        groups.setdefault(fixed, []).append(name)
    return list(groups.values())


#: steps per compiled chunk (``compile=True``; a 1000-step episode is 125 chunks).
CHUNK = 8

#: :class:`PendulumConfig` fields that change no population's records (the settings are bound
#: one population at a time; the rest only shape the summary).
_SUMMARY_ONLY = ("figure", "algos", "tail", "hold_seconds")

#: reading fields added after checkpoints existed, with their defaults (the readings the figures
#: ran before): hashed only when they differ, so that those checkpoints keep their hash
_PROTOCOL_READINGS = {
    "sigma_max": 5.0,
    "sigma_map": "sigmoid",
    "init_angle_noise": 0.0,
    "init_velocity_noise": 0.0,
}
_SETTING_READINGS = {"policy_velocity_scale": None, "c_init": None}


def setting_hash(cfg: PendulumConfig, settings: list[PendulumAlgoConfig]) -> str:
    """The hash that binds a population's checkpoint: the protocol (``cfg`` without its
    settings and the summary-only fields) and the settings trained together, in order. A
    population's numbers depend on nothing else (each is seeded by ``cfg.seed``), so figures or
    jobs that train the same population share its checkpoint."""
    protocol = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in _SUMMARY_ONLY}
    # compiled chunks draw other random numbers (they depend on the chunk length): hashed with
    # it, and only when on, so that the eager protocol's checkpoints keep the hash they had
    # before the option existed
    if protocol.pop("compile"):
        protocol["compile_chunk"] = CHUNK
        if any(s.adjust_hidden for s in settings):
            # Algorithm 3 ran eagerly under compile=True before it compiled: its compiled
            # checkpoints are bound apart from those
            protocol["compile_adjuster"] = True
    for name, default in _PROTOCOL_READINGS.items():
        if protocol[name] == default:
            del protocol[name]
    hashed = [
        {
            f.name: getattr(s, f.name)
            for f in fields(s)
            if _SETTING_READINGS.get(f.name, ()) != getattr(s, f.name)
        }
        for s in settings
    ]
    return run_hash({**protocol, "settings": hashed})


def build_population(cfg: PendulumConfig, settings: list[PendulumAlgoConfig]):
    """Env, policy, loss and adjuster of a population of ``len(settings) × runs``
    learners (seeded by ``cfg.seed``; learner ``g·runs + i`` is run i of setting g, and run i
    starts from the same θ0 in every setting). Returns also the per-learner α_θ ``[G·runs]``."""
    a = settings[0]
    R, G = cfg.runs, len(settings)
    N = G * R

    def sweep(field_name: str) -> float | torch.Tensor:
        return per_setting([getattr(s, field_name) for s in settings], R)

    # validate=False: every torque comes from a finite θ (a learner whose θ leaves the bound
    # is restored before its next action, see train_setting) and the runner resets every
    # finished episode, so the per-step torque check (a host sync) could never fire
    scales = [
        cfg.velocity_scale if s.velocity_scale is None else s.velocity_scale for s in settings
    ]
    env = PendulumSwingUpEnv(
        batch_size=[N],
        velocity_scale=scales[0]
        if len(set(scales)) == 1
        else [v for v in scales for _ in range(R)],
        episode_seconds=cfg.episode_seconds,
        seed=cfg.seed + 1,
        init_angle_noise=cfg.init_angle_noise,
        init_velocity_noise=cfg.init_velocity_noise,
        validate=False,
    )
    if cfg.compile_env:
        env.compile()
    # the policy's input scaling [ẋ/v_p, sin x, cos x] per learner (None: unscaled, fig 3.6b)
    v_p = [s.policy_velocity_scale for s in settings]
    input_scale = None
    if any(v is not None for v in v_p):
        rows = [[1.0 if v is None else 1.0 / v, 1.0, 1.0] for v in v_p]
        input_scale = torch.tensor(rows, dtype=torch.float64).repeat_interleave(R, 0)
    kw = dict(max_hidden=a.max_hidden or a.n_hidden, sigma_min=cfg.sigma_min)
    kw.update(sigma_max=cfg.sigma_max, sigma_map=cfg.sigma_map)

    def mlp(n: int, **more) -> GaussianMLPPolicy:
        gen = torch.Generator().manual_seed(cfg.seed)
        return GaussianMLPPolicy(3, a.n_hidden, population_shape=(n,), generator=gen, **kw, **more)

    # run i of every setting starts from θ0 of run i of the first
    first = mlp(R)
    policy = mlp(N, theta0=first.theta.detach().repeat(G, 1), input_scale=input_scale)
    rbf = NormalizedRBF(tuple(a.rbf))
    fmap = rbf.from_observation
    steps_per_episode = env.episode_steps
    name = ALGOS[a.algo]
    if name == "nac":
        networks: tuple = (policy,)
        kwargs = dict(
            feature_map=fmap,
            gamma=a.gamma,
            lam=a.lam_w,
            beta=a.beta,
            update_every=None,
            update_at_done=True,
            angle=a.angle or None,
            # updates only at episode ends: fold the rank-one statistics in blocks
            max_pending=DEFAULT_NAC_MAX_PENDING,
        )
    else:
        critic = TDLambdaValueCritic(
            rbf.n_features,
            alpha_v=a.alpha_v,
            gamma=a.gamma,
            lam=a.lam_v,
            population_shape=(N,),
            feature_map=fmap,
            max_gain=a.max_gain,
        )
        networks = (policy, critic)
        if name == "kimura_ac":
            kwargs = dict(gamma=a.gamma, lam=sweep("lam_w"))
        else:
            kwargs = dict(
                gamma=a.gamma,
                lam_w=sweep("lam_w"),
                beta=sweep("beta"),
                alpha_w=sweep("alpha_w"),
                normalize_step=True,
                norm_forgetting=1.0 - 1.0 / (cfg.norm_window_episodes * steps_per_episode),
                max_gain=a.max_gain,
            )
        if name == "extended_ntd":
            b2 = "analytic" if a.algo == "extended_ntd_star" else "learned"
            kwargs.update(alpha_b=a.alpha_b, lam_b=a.lam_b, b2=b2)
    loss = build_loss(name, *networks, max_fisher_norm=a.max_fisher_norm, **kwargs)
    alpha_theta = torch.as_tensor(sweep("alpha_theta"), dtype=policy.theta.dtype).expand(N)
    adjuster = None
    if a.adjust_hidden:
        c_init = None  # c_max unless a setting starts c₋₁ elsewhere
        if any(s.c_init is not None for s in settings):
            c_init = per_setting([s.c_max if s.c_init is None else s.c_init for s in settings], R)
        adjuster = HiddenUnitAdjuster(
            k=a.k,
            c_max=sweep("c_max"),
            chi_max=a.chi_max,
            e_max=a.e_max,
            population_shape=(N,),
            c_init=c_init,
        )
    return env, policy, loss, adjuster, alpha_theta


def train_setting(
    cfg: PendulumConfig,
    a: PendulumAlgoConfig | list[PendulumAlgoConfig],
    checkpoint: Path | None = None,
    desc: str | None = None,
) -> dict[str, torch.Tensor]:
    """Train one setting (or a group of settings as one population, see
    :func:`group_settings`) through :func:`~torchrl_nsg.episodic.run_episodes`, its checkpoint
    bound to :func:`setting_hash`; returns its per-episode records ``[episodes, G·runs]``
    (``upright`` counts the steps within ``hold_angle`` of upright)."""
    settings = a if isinstance(a, list) else [a]
    env, policy, loss, adjuster, alpha_theta = build_population(cfg, settings)
    R = cfg.runs * len(settings)
    stats = EpisodeStats(loss, R, policy.theta.dtype, math.cos(cfg.hold_angle), cfg.theta_limit)
    return run_episodes(
        env,
        loss,
        alpha_theta,
        stats,
        episodes=cfg.episodes,
        warmup_episodes=cfg.warmup_episodes,
        adjuster=adjuster,
        checkpoint=checkpoint,
        config_hash=setting_hash(cfg, settings),
        resume=cfg.resume,
        checkpoint_every=cfg.checkpoint_every,
        compile=cfg.compile,
        chunk=CHUNK,
        progress=cfg.progress,
        desc=desc,
    )


@driver(lambda cfg: 1)  # [30, 62] tensors: intra-op threads only add synchronization
def run(cfg: PendulumConfig, out_dir: Path) -> dict:
    """Train every setting of ``cfg.algos``; write ``<figure>.png``, ``<figure>.csv`` and
    ``summary.json`` into ``out_dir`` and return the summary."""
    results: dict[str, dict[str, torch.Tensor]] = {}
    summary: dict = {
        "figure": cfg.figure,
        "runs": cfg.runs,
        "episodes": cfg.episodes,
        "warmup_episodes": cfg.warmup_episodes,
        "tail_episodes": min(cfg.tail, cfg.episodes),
        "settings": {},
    }
    rows = []
    trained: dict[str, tuple[dict[str, torch.Tensor], float]] = {}
    for names in group_settings(cfg.algos):
        torch.manual_seed(cfg.seed)
        tag = "+".join(names)
        res = train_setting(
            cfg,
            [cfg.algos[n] for n in names],
            out_dir / cfg.checkpoint_dir / f"{_file_name(tag)}.pt",
            desc=tag,
        )
        wall = float(res.pop("train_seconds"))
        for name, part in zip(names, split_settings(res, cfg.runs), strict=True):
            trained[name] = (part, wall)
    for name, a in cfg.algos.items():
        res, wall = trained[name]
        results[name] = res
        reward, alive = res["reward"], res["alive"]
        mean = live_mean(reward, alive)
        tail = slice(max(cfg.episodes - cfg.tail, 0), cfg.episodes)
        held = _held(cfg, res["upright"])  # [E, runs]
        hold = live_mean(held.double(), alive)
        live_end = alive[-1]
        held_tail = held[tail].double().mean(0)  # per run: fraction of the tail episodes held
        summary["settings"][name] = {
            "algo": a.algo,
            "rbf": list(a.rbf),
            "velocity_scale": cfg.velocity_scale if a.velocity_scale is None else a.velocity_scale,
            "final_average_reward": nanmean(mean[tail]),
            "final_median_reward": median_run(reward[tail], live_end),
            "final_rotations": nanmean(live_mean(res["rotations"].double(), alive)[tail]),
            "diverged": int((res["diverged_at"] >= 0).sum()),
            "divergence_rate": float((res["diverged_at"] >= 0).double().mean()),
            "final_hidden_units": float(res["hidden"][-1].double().mean()),
            "final_criterion": nanmean(live_mean(res["criterion"], alive)[tail]),
            "final_hold_fraction": nanmean(hold[tail]),
            "swing_up_runs": int(((held_tail >= 0.5) & live_end).sum()),
            "live_runs": int(live_end.sum()),
            **_stability_summary(cfg, a, res),
            "wall_time_s": round(wall, 1),
            "population": "+".join(next(g for g in group_settings(cfg.algos) if name in g)),
        }
        cols = [
            (mean, ".6f"),
            (live_std(reward, alive), ".6f"),
            (live_mean(res["rotations"].double(), alive), ".4f"),
            (alive.sum(-1), "d"),
            (res["hidden"].double().mean(-1), ".3f"),
            (live_mean(res["criterion"], alive), ".6g"),
            (hold, ".4f"),
            (live_median(res["gain_peak"], alive), ".6g"),
            (live_mean(res["overshoot"], alive), ".6g"),
            (live_median(res["direction_norm"], alive), ".6g"),
            (live_median(res["fisher_norm"], alive), ".6g"),
        ]
        for e in range(reward.shape[0]):
            rows.append([name, a.algo, e + 1, *(format(c[e], f) for c, f in cols)])
    header = ["setting", "algo", "episode", "reward_mean", "reward_std", "rotations_mean"]
    header += ["live_runs", "hidden_mean", "criterion_mean", "hold_fraction"]
    header += ["gain_peak_median", "overshoot_share", "direction_norm_median", "fisher_norm_median"]
    write_csv(out_dir / f"{cfg.figure}.csv", header, rows)
    write_json(out_dir / "summary.json", summary)
    if cfg.plot:
        _plot(cfg, results, out_dir / f"{cfg.figure}.png")
    return summary


#: the env's control period Δt (thesis §3.2.5; the driver's envs use the default).
_DT = 0.02


def _held(cfg: PendulumConfig, upright: torch.Tensor) -> torch.Tensor:
    """Swing-up-and-hold per episode and run ``[E, runs]`` (bool) from the recorded upright
    streaks: the pendulum ended the episode upright (|x| < ``hold_angle``) and had stayed so for
    at least the last ``hold_seconds`` without interruption (a rotating pendulum passes the
    bottom every turn, so it never holds)."""
    need = max(1, round(cfg.hold_seconds / _DT))
    return upright >= need


def _file_name(tag: str) -> str:
    return "".join(c if c.isalnum() or c in "-_+." else "_" for c in tag)


DIVERGENCE_CRITERION = (
    "after a policy step, theta not finite or some |theta_i| > theta_limit, or the loss's "
    "direction not finite"
)


def _stability_summary(cfg: PendulumConfig, a: PendulumAlgoConfig, res: dict) -> dict:
    """The setting's stability options, the divergence criterion and
    :func:`~torchrl_nsg.episodic.diagnostics_summary` of its records after the warm-up."""
    return {
        "max_gain": a.max_gain,
        "max_fisher_norm": a.max_fisher_norm,
        "divergence_criterion": f"{DIVERGENCE_CRITERION} (theta_limit = {cfg.theta_limit:g})",
        **diagnostics_summary(res, cfg.warmup_episodes),
    }


def _plot(cfg: PendulumConfig, results: dict, path: Path) -> None:
    plt = pyplot()

    show_hidden = any(a.adjust_hidden for a in cfg.algos.values())
    show_crit = any(torch.isfinite(r["criterion"]).any() for r in results.values())
    panels = 2 + int(show_hidden) + int(show_crit)
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 4.2))
    ep = None
    for name, res in results.items():
        alive = res["alive"]
        ep = torch.arange(1, res["reward"].shape[0] + 1).numpy()
        label = f"{name} ({int((res['diverged_at'] >= 0).sum())} div.)"
        axes[0].plot(ep, live_mean(res["reward"], alive).numpy(), label=label, lw=1.2)
        axes[1].plot(ep, live_mean(res["rotations"].double(), alive).numpy(), lw=1.2)
        i = 2
        if show_hidden:
            axes[i].plot(ep, res["hidden"].double().mean(-1).numpy(), lw=1.2)
            i += 1
        if show_crit:
            axes[i].plot(ep, live_mean(res["criterion"], alive).numpy(), lw=1.2)
    for ax in axes:
        ax.axvline(cfg.warmup_episodes, color="gray", ls=":", lw=0.8)
        ax.set_xlabel("episode")
    axes[0].set_ylabel("average reward per step")
    axes[0].set_title(f"(a) average reward, mean over the live runs of {cfg.runs}")
    axes[0].legend(fontsize=8)
    axes[1].set_ylabel("rotations per episode")
    axes[1].set_title("(b) rotations")
    i = 2
    if show_hidden:
        axes[i].set_ylabel("hidden units")
        axes[i].set_title("hidden units (Algorithm 3)")
        i += 1
    if show_crit:
        axes[i].set_ylabel(r"$\hat c(\pi)$")
        axes[i].set_title(r"criterion $\hat c(\pi)$ = mean $|\hat B(s_t)|$")
    fig.tight_layout()
    save_figure(fig, path)
