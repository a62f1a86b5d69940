"""Pendulum swing-up experiments (thesis §3.2.5, §3.3.3, §3.4.3): figs 3.7, 3.8, 3.11, 3.13–3.15.

One runner serves every pendulum figure: each entry of ``algos`` (NTD, extended NTD, extended
NTD*, NAC or Kimura's AC, with its RBF grid and meta-parameters) trains a population of ``runs``
independent learners — policy ``theta [runs, d]``, a batch of ``runs`` pendulums
(:class:`~torchrl_nsg.envs.PendulumSwingUpEnv`), critics per learner — for ``episodes`` episodes
of 20 s (1000 control steps), with per-step updates (slices of T = 1, as Table 3.1).

**Protocol, as the thesis states it.**

* Policy: :class:`~torchrl_nsg.modules.GaussianMLPPolicy` (fig 3.6b, 10 hidden units, θ_i ~
  U[−.5, .5] per run). Value critic: TD(λ_v) on a normalized RBF network
  (:class:`~torchrl_nsg.modules.NormalizedRBF`, grid ``rbf``), v = 0 initially.
* The first ``warmup_episodes`` (100) episodes update the critics only, not the policy.
* NTD's α_w = α̃_w / E{‖ψ‖}: the thesis re-computes the mean of ‖ψ‖ every ten episodes over the
  last ten; here it is :class:`~torchrl_nsg.objectives.NTDLoss`'s running mean with forgetting
  ρ = 1 − 1/(10 · 1000) per step (an exponential window of ten episodes), updated every step.
* NAC solves and updates the policy only at the end of each episode (``update_every=None``,
  Peters' angle criterion ε = ``angle``).
* Table 3.4's meta-parameters are the defaults of each figure's config (``conf/fig3_*.yaml``);
  the table's single "λ" column is NTD's λ_w, Kimura's policy-trace λ and NAC's LSTD-Q λ.
* Episode ends are truncations (the 20 s limit): the losses reset their traces there
  (``("next", "done")``) and bootstrap from V̂ of the last state.
* Where the thesis is silent, the readings are fields whose defaults are the ones taken
  (docs/design.md, *Pendulum readings*): the policy's ẋ input unscaled
  (:attr:`PendulumAlgoConfig.policy_velocity_scale`), σ = σ_min + (σ_max − σ_min)·sig(z)
  (``sigma_min``, ``sigma_max``, ``sigma_map``), each episode starting hanging down at rest
  (``init_angle_noise``, ``init_velocity_noise``), the 5×5 figures on Table 3.4's 15×15 rows
  (their configs).

**Divergence** (fig 3.8 reports divergence rates). After every policy step a learner whose θ is
not finite or exceeds ``theta_limit`` in absolute value, or whose loss reports ``diverged``, is
stopped: θ is restored to its last good value and never updated again (its pendulum keeps
swinging, so the population's tensors keep their shape), it is counted in ``diverged``, and its
episodes from then on are left out of the averages ("Figure 3.8 does not use the results of the
episodes where the parameters diverged"). The other learners are unaffected: every recursion is
per learner.

**Sweeps as populations.** Settings that differ only in per-learner hyper-parameters (NTD's β,
α_θ, α̃_w, λ_w; Kimura's α_θ, λ; every algorithm's reward velocity scale v_s, one per pendulum —
:data:`SWEEPABLE`) train as one population of
``settings × runs`` learners (fig 3.8's four λ_w cost about as much as one); run i starts from
the same θ0 in every setting. ``wall_time_s`` in the summary is the training time of the
whole population (summed over the processes that resumed it).

**Hidden units** (§3.4, figs 3.13–3.15): with ``adjust_hidden`` the policy has ``max_hidden``
slots and :class:`~torchrl_nsg.modules.HiddenUnitAdjuster` (Algorithm 3) runs on extended NTD's
|B̂(s_t)| after the warm-up, calling ``add_hidden_unit`` per learner.

**Checkpoints.** Every ``checkpoint_every`` episodes (and at the end) the whole state of the
setting (policy, loss with its critics, optimizer, adjuster, divergence bookkeeping, records,
the global RNG that samples the actions, the training time so far) is saved atomically to
``<checkpoint_dir>/<name>.pt`` (``checkpoints/`` of the run directory unless absolute); with
``resume`` a run restarts from there and gives the same results as an uninterrupted one
(checkpoints sit at episode boundaries, where the pendulums are reset deterministically). The
file is read and checked with the runner's helpers (:mod:`torchrl_nsg._io`: a truncated or
foreign file, another config or a state that does not fit is refused naming
``checkpoint_path``); run_online's own ``checkpoint_path`` is not used, since one call of it
is one episode and the setting's state (adjuster, divergence bookkeeping, per-episode
records) lives outside the runner. A
checkpoint is bound to its population (:func:`setting_hash`: the protocol and the settings
trained together), not to the whole figure, so one figure can be split across processes::

    python trainers/fig3_11.py '~algos.NAC' '~algos.AC' checkpoint_dir=/abs/ckpt hydra.run.dir=A
    python trainers/fig3_11.py '~algos.extended_NTD' '~algos.extended_NTD_star' '~algos.NTD' \
        checkpoint_dir=/abs/ckpt hydra.run.dir=B
    python trainers/fig3_11.py checkpoint_dir=/abs/ckpt     # trains nothing: reads, plots

(the jobs must train disjoint settings; a population that is finished is only read).

**Swing up and hold** (our definition; the thesis shows curves, not a success count). A run
*holds* in an episode when the pendulum ends the episode upright, |x| < ``hold_angle`` (π/4),
and has stayed so without interruption for at least the last ``hold_seconds`` (5 s, a quarter of
the episode): the driver records per step the length of the current upright streak, and its
value at the episode's end (``upright``). A rotating pendulum passes the bottom every turn, so
the rotating plateau never holds. A run *has obtained the swing-up policy* when it is live and
holds in at least half of the last ``tail`` episodes.

**Speed.** The per-step path is :func:`~torchrl_nsg.training.run_online` (no TensorDict, no
autograd) with a ``step_hook`` of a dozen tensor ops (:class:`_EpisodeStats`: the sums, the
upright streak, the divergence check); the env is built with ``validate=False`` (every torque
comes from a finite, bounded θ, see *Divergence*), and ``compile_env`` runs its RK4 step as one
compiled kernel (:meth:`~torchrl_nsg.envs.PendulumSwingUpEnv.compile`: inductor, equal to the
eager step to rounding, not bit for bit; tens of seconds to compile once per process).
``compile`` runs each episode as run_online's compiled chunks of :data:`CHUNK` steps (policy,
env, loss, θ update and the hook in one inductor graph; :mod:`torchrl_nsg._compiled`): the
same process with other random draws (the action noise of a chunk is drawn up front), so it is
part of the checkpoints' hash and does not reproduce an eager run's numbers; given the same
noise it does (tests). Compiled: NTD, extended NTD and NTD*, Kimura's AC. Eager under
``compile``: Algorithm 3 (it adds units by a host decision per step); NAC's per-episode solve
does not trace into one graph and runs its chunks eagerly (with a warning). The first episode
compiles (minutes with inductor's on-disk cache cold, seconds warm). bench/bench_pendulum.py
measures both.

**Outputs** (``run``): ``<figure>.png`` (average reward per episode, rotations per episode and,
when relevant, hidden units and ĉ(π)), ``<figure>.csv`` (per setting and episode: mean/std of the
episode's average reward over the live runs, mean rotations, live runs, mean hidden units, mean
ĉ, the fraction of live runs that hold) and ``summary.json`` (final average reward over the last
``tail`` episodes — the live runs' mean and the median run —, rotations, hold fraction, runs
that obtained the swing-up policy, divergence rate, hidden units, wall time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import torch

from torchrl_nsg._io import atomic_save, check_checkpoint, load_checkpoint, load_module_state
from torchrl_nsg._tracing import host_any
from torchrl_nsg._validation import (
    check_in_range,
    check_int,
    check_path,
    check_positive,
    check_positive_or_none,
)
from torchrl_nsg.envs import PendulumSwingUpEnv
from torchrl_nsg.experiments._common import pyplot, run_hash, save_figure, write_csv, write_json
from torchrl_nsg.modules import (
    GaussianMLPPolicy,
    HiddenUnitAdjuster,
    NormalizedRBF,
    TDLambdaValueCritic,
)
from torchrl_nsg.objectives import (
    DEFAULT_NAC_MAX_PENDING,
    ExtendedNTDLoss,
    NTDLoss,
    build_loss,
)
from torchrl_nsg.training import run_online, threads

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
_LABELS = {
    "ntd": "NTD",
    "extended_ntd": "extended NTD",
    "extended_ntd_star": "extended NTD*",
    "nac": "NAC",
    "kimura_ac": "AC",
}


@dataclass
class PendulumAlgoConfig:
    """One setting: algorithm, critic features and meta-parameters (Table 3.4's names).

    ``lam_w`` is NTD's λ_w, Kimura's policy-trace λ and NAC's LSTD-Q λ; ``alpha_w`` is NTD's
    α̃_w (normalized by E‖ψ‖); ``angle`` is NAC's ε in radians (0: update at every episode end);
    ``alpha_b``, ``lam_b`` are extended NTD's; ``k``, ``c_max``, ``chi_max``, ``e_max`` are
    Algorithm 3's (with ``adjust_hidden``). ``velocity_scale`` overrides the figure's v_s of the
    reward for this setting (``None``: :attr:`PendulumConfig.velocity_scale`), so both readings
    (50π, 5π) of one algorithm train as one population. ``policy_velocity_scale`` divides the
    policy's ẋ input (fig 3.6b's network sees [ẋ/v_p, sin x, cos x]; ``None``, the default, feeds
    ẋ unscaled as the figure draws it; docs/design.md, *Pendulum readings*); per
    learner, so both readings train as one population too.

    ``max_gain`` and ``max_fisher_norm`` are the stability options beyond the thesis
    (docs/design.md, *Stability options*; ``None``, the default, is the thesis's algorithm):
    the bound on the per-step gain of every LMS-type recursion of the setting (NTD's ŵ,
    extended NTD's B̂, the TD(λ) critic; NAC's recursions are least squares and have none),
    and the Fisher-length bound of the actor's direction (every algorithm)."""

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
    velocity_scale: float | None = None
    policy_velocity_scale: float | None = None
    max_gain: float | None = None
    max_fisher_norm: float | None = None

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
        for name in ("velocity_scale", "policy_velocity_scale"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        for name in ("max_gain", "max_fisher_norm"):
            check_positive_or_none(name, getattr(self, name))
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
    """A pendulum figure: its settings and the shared protocol (module docstring).

    Readings where the thesis is silent (docs/design.md, *Pendulum readings*), each defaulting
    to the one the figures have always run: ``sigma_min``, ``sigma_max`` and ``sigma_map``
    (``"sigmoid"``: σ = σ_min + (σ_max − σ_min)·sig(z); ``"softplus"``: σ = σ_min + softplus(z),
    no ceiling, ``sigma_max`` unused) of the policy's σ output;
    ``init_angle_noise`` a, ``init_velocity_noise`` b of each episode's start x₀ = π + U(−a, a),
    ẋ₀ = U(−b, b) (0, 0: hanging down at rest; a = π: an angle uniform on the circle)."""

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
#: fields that may differ between the settings of one population (per-learner values).
SWEEPABLE = {
    "ntd": _NTD_FAMILY,
    "extended_ntd": _NTD_FAMILY,
    "extended_ntd_star": _NTD_FAMILY,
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
_SETTING_READINGS = {"policy_velocity_scale": None}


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
        values = [getattr(s, field_name) for s in settings]
        if all(v == values[0] for v in values):
            return float(values[0])
        return torch.tensor(values, dtype=torch.float64).repeat_interleave(R)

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
    max_hidden = a.max_hidden or a.n_hidden
    # the policy's input scaling [ẋ/v_p, sin x, cos x] per learner (None: unscaled, fig 3.6b)
    v_p = [s.policy_velocity_scale for s in settings]
    input_scale = None
    if any(v is not None for v in v_p):
        rows = [[1.0 if v is None else 1.0 / v, 1.0, 1.0] for v in v_p]
        input_scale = torch.tensor(rows, dtype=torch.float64).repeat_interleave(R, 0)
    sigma = dict(sigma_min=cfg.sigma_min, sigma_max=cfg.sigma_max, sigma_map=cfg.sigma_map)
    first = GaussianMLPPolicy(
        3,
        a.n_hidden,
        max_hidden=max_hidden,
        population_shape=(R,),
        generator=torch.Generator().manual_seed(cfg.seed),
        **sigma,
    )
    policy = GaussianMLPPolicy(
        3,
        a.n_hidden,
        max_hidden=max_hidden,
        population_shape=(N,),
        generator=torch.Generator().manual_seed(cfg.seed),
        theta0=first.theta.detach().repeat(G, 1),
        input_scale=input_scale,
        **sigma,
    )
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
        adjuster = HiddenUnitAdjuster(
            k=a.k, c_max=a.c_max, chi_max=a.chi_max, e_max=a.e_max, population_shape=(N,)
        )
    return env, policy, loss, adjuster, alpha_theta


#: the entries of a setting's checkpoint (:func:`train_setting`)
_SAVED = (
    "step", "config_hash", "loss", "adjuster", "env", "alive", "diverged_at", "good", "records",
    "rng", "train_seconds",
)  # fmt: skip
_RECORDS = ("reward", "rotations", "alive", "hidden", "criterion", "upright")
#: per-episode diagnostics of the estimators' stability (docs/design.md, *Stability options*).
_DIAGNOSTICS = ("gain_peak", "overshoot", "direction_norm", "fisher_norm")


class _EpisodeStats(torch.nn.Module):
    """The per-step bookkeeping of :func:`train_setting`, as run_online's ``step_hook`` (tensor
    ops only, so that compiled chunks trace it): the episode's reward and ĉ sums and upright
    streak, and (``learn`` on, after the warm-up) the divergence check of the module docstring:
    a learner whose θ is not finite or past ``theta_limit``, or whose direction is not finite,
    gets its last good θ back and is stopped (the returned mask). Buffers ``[R]``; ``criterion``
    is the step's ĉ (Algorithm 3 reads it), ``episode`` and ``learn`` are 0-d.

    Stability diagnostics (NTD family): ``gain_peak`` the episode's largest gain
    α_w·|ψ_tᵀz_w| of the ŵ recursion *before* any ``max_gain`` cap (so faithful and bounded runs
    report the same quantity, read from the loss's buffers after the step), ``overshoots`` the
    number of its steps with that gain above 2 (where the thesis's recursion overshoots)."""

    def __init__(self, loss, R: int, dtype: torch.dtype, cos_hold: float, limit: float) -> None:
        super().__init__()
        # not submodules: neither state nor part of the key; θ keeps its identity (growth and
        # load_state_dict write in place), so it and the direction method are looked up once
        dd = self.__dict__
        dd["_loss"], dd["_theta"], dd["_direction"] = loss, loss.actor_network.theta, loss.direction
        self.cos_hold, self.limit = cos_hold, limit
        self.has_b = isinstance(loss, ExtendedNTDLoss)
        self.has_w = isinstance(loss, NTDLoss)
        # with max_gain the loss's own monitor already holds the step's uncapped gain
        dd["_w_gain"] = loss._modules.get("gain_monitor") if self.has_w else None
        for name in ("reward_sum", "crit_sum", "streak", "criterion", "gain_peak", "overshoots"):
            self.register_buffer(name, torch.zeros(R, dtype=dtype))
        self.register_buffer("alive", torch.ones(R, dtype=torch.bool))
        self.register_buffer("diverged_at", torch.full((R,), -1, dtype=torch.long))
        self.register_buffer("good", dd["_theta"].detach().clone())
        self.register_buffer("episode", torch.zeros((), dtype=torch.long))
        self.register_buffer("learn", torch.zeros((), dtype=torch.bool))

    def begin(self, episode: int, learn: bool) -> None:
        """Zero the episode's sums and streak; set the episode number and ``learn``."""
        for b in (self.reward_sum, self.crit_sum, self.streak, self.gain_peak, self.overshoots):
            b.zero_()
        self.episode.fill_(episode)
        self.learn.fill_(learn)

    def forward(self, tr) -> torch.Tensor:
        b, dd = self._buffers, self.__dict__  # (nn.Module's attribute lookup is slow per step)
        b["reward_sum"].add_(tr.reward)
        # cos x > cos(hold_angle): the streak of steps upright without interruption
        b["streak"].add_(1.0).mul_(tr.next_observation[..., 2] > self.cos_hold)
        if self.has_b:
            loss = dd["_loss"]
            c_t = loss.criterion()
            loss.reset_criterion()
            b["crit_sum"].add_(c_t)
            b["criterion"].copy_(c_t)
        if self.has_w:  # the ŵ step's uncapped gain α_w·|ψ_tᵀz_w| (z_w, α_w of this step)
            mon = dd["_w_gain"]
            if mon is not None:
                g = mon._buffers["gain"]
            else:
                lb = dd["_loss"]._buffers
                g = torch.linalg.vecdot(tr.score, lb["z_w"]).abs_().mul_(lb["step_size"])
            torch.maximum(b["gain_peak"], g, out=b["gain_peak"])
            b["overshoots"].add_(g > 2.0)
        theta, alive, good = dd["_theta"], b["alive"], b["good"]
        # amax propagates NaN, and NaN ≤ limit, NaN < inf are false: the two reductions flag a
        # θ that is not finite or past the limit and a direction that is not finite (which
        # run_online did not apply; the learner is stopped all the same)
        bad = ~(theta.abs().amax(-1) <= self.limit)
        bad |= ~(dd["_direction"]().abs().amax(-1) < math.inf)
        new = bad & alive & b["learn"]
        # eager: nothing to restore unless a learner stops (the traced graph cannot branch)
        if host_any(new):
            theta.copy_(torch.where(new.unsqueeze(-1), good, theta))
            alive.logical_and_(~new)
            b["diverged_at"].copy_(torch.where(new, b["episode"], b["diverged_at"]))
        # θ of a stopped learner never moves again (its α is 0 from here), so this equals
        # keeping its last good θ; in the warm-up θ does not move (α = 0)
        good.copy_(theta)
        return new


def train_setting(
    cfg: PendulumConfig,
    a: PendulumAlgoConfig | list[PendulumAlgoConfig],
    checkpoint: Path | None = None,
    desc: str | None = None,
) -> dict[str, torch.Tensor]:
    """Train one setting (or a group of settings as one population, see
    :func:`group_settings`); returns per-episode records ``[episodes, G·runs]``: ``reward``
    (the episode's average reward), ``rotations``, ``alive`` (not diverged during or before it),
    ``hidden`` (active units at its end), ``criterion`` (mean |B̂(s_t)| over it; NaN without B̂),
    ``upright`` (steps at the episode's end during which the pendulum has stayed within
    ``hold_angle`` of upright, |x| < hold_angle without interruption: 0 if it is not upright at
    the last step), the stability diagnostics ``gain_peak`` (the episode's largest uncapped gain
    of the ŵ recursion, :class:`_EpisodeStats`), ``overshoot`` (the share of its steps with that
    gain above 2), ``direction_norm`` (‖direction‖ at its end) and ``fisher_norm`` (the running
    ‖direction‖_F̂ at its end; NaN unless ``max_fisher_norm``), ``diverged_at`` ``[G·runs]``
    (episode of divergence, −1 if never) and ``train_seconds`` (0-d: the training time, summed
    over the processes that resumed it)."""
    settings = a if isinstance(a, list) else [a]
    env, policy, loss, adjuster, alpha_theta = build_population(cfg, settings)
    R = cfg.runs * len(settings)
    dtype = policy.theta.dtype
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in (*_RECORDS, *_DIAGNOSTICS)}
    stats = _EpisodeStats(loss, R, dtype, math.cos(cfg.hold_angle), cfg.theta_limit)
    chash = setting_hash(cfg, settings)
    start, trained_s = 0, 0.0
    if checkpoint is not None and cfg.resume and checkpoint.exists():
        state = load_checkpoint(checkpoint, _SAVED)
        check_checkpoint(state, chash, cfg.episodes)
        load_module_state(loss, state["loss"], "loss")  # the policy is the loss's actor_network
        if adjuster is not None:
            load_module_state(adjuster, state["adjuster"], "adjuster")
        env.set_run_state(state["env"])
        for name in ("alive", "diverged_at", "good"):
            getattr(stats, name).copy_(state[name])
        rec = {k: list(v) for k, v in state["records"].items()}
        torch.set_rng_state(state["rng"])
        start, trained_s = state["step"], state["train_seconds"]
    alive = stats.alive
    t0 = time.perf_counter()

    def save(episode: int) -> None:
        if checkpoint is None:
            return
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        atomic_save(
            {
                "step": episode,  # episodes (the run length check_checkpoint compares)
                "config_hash": chash,
                "loss": loss.state_dict(),
                "adjuster": None if adjuster is None else adjuster.state_dict(),
                "env": env.get_run_state(),
                "alive": alive,
                "diverged_at": stats.diverged_at,
                "good": stats.good,
                "records": {k: torch.stack(v) if v else torch.empty(0) for k, v in rec.items()},
                "rng": torch.get_rng_state(),
                "train_seconds": trained_s + time.perf_counter() - t0,
            },
            checkpoint,
        )

    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.episodes, initial=start, desc=desc, leave=False, mininterval=1.0)
    T = env.episode_steps
    on_step = None
    if adjuster is not None:  # Algorithm 3: a host decision per step, so never compiled

        def on_step(t: int, tr) -> None:
            if bool(stats.learn):
                add = adjuster.step(torch.where(alive, stats.criterion, 0.0)) & alive
                if bool(add.any()):
                    adjuster.apply(policy, add)

    compiled = cfg.compile and adjuster is None
    for episode in range(start, cfg.episodes):
        learn = episode >= cfg.warmup_episodes
        stats.begin(episode, learn)
        lr = alpha_theta * alive if learn else torch.zeros_like(alpha_theta)
        run_online(
            env, loss, steps=T, lr=lr, step_hook=stats, on_step=on_step, compile=compiled,
            chunk=CHUNK,
        )  # fmt: skip
        reward_sum = stats.reward_sum
        rec["reward"].append(reward_sum / T)
        rec["rotations"].append(env.rotations.squeeze(-1).to(torch.long).clone())
        rec["alive"].append(alive.clone())
        rec["hidden"].append(policy.n_active.clone())
        crit = stats.crit_sum / T if stats.has_b else torch.full((R,), math.nan)
        rec["criterion"].append(crit)
        rec["upright"].append(stats.streak.to(torch.long))
        nan = torch.full((R,), math.nan, dtype=dtype)
        rec["gain_peak"].append(stats.gain_peak.clone() if stats.has_w else nan)
        rec["overshoot"].append(stats.overshoots / T if stats.has_w else nan)
        rec["direction_norm"].append(loss.direction().norm(dim=-1))
        fisher = loss.fisher_norm()
        rec["fisher_norm"].append(nan if fisher is None else fisher)
        if bar is not None:
            bar.update(1)
            live = alive.sum().item()
            r = (reward_sum / T)[alive].mean().item() if live else math.nan
            bar.set_postfix(R=f"{r:.3f}", live=live)
        if cfg.checkpoint_every and (episode + 1) % cfg.checkpoint_every == 0:
            save(episode + 1)
    if start < cfg.episodes:  # a finished population that was only read is not rewritten
        save(cfg.episodes)
        trained_s += time.perf_counter() - t0
    if bar is not None:
        bar.close()
    out = {k: torch.stack(v) for k, v in rec.items()}
    out["diverged_at"] = stats.diverged_at.clone()
    out["train_seconds"] = torch.tensor(trained_s)
    return out


def run(cfg: PendulumConfig, out_dir: str | Path) -> dict:
    """Train every setting of ``cfg.algos``; write ``<figure>.png``, ``<figure>.csv`` and
    ``summary.json`` into ``out_dir`` and return the summary."""
    with threads(1):  # [30, 62] tensors: intra-op threads only add synchronization
        return _run(cfg, Path(out_dir))


def _run(cfg: PendulumConfig, out_dir: Path) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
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
        R = cfg.runs
        for g, name in enumerate(names):
            part = {k: v[..., g * R : (g + 1) * R] for k, v in res.items()}
            trained[name] = (part, wall)
    for name, a in cfg.algos.items():
        res, wall = trained[name]
        results[name] = res
        reward, alive = res["reward"], res["alive"]
        mean = _live_mean(reward, alive)
        tail = slice(max(cfg.episodes - cfg.tail, 0), cfg.episodes)
        held = _held(cfg, res["upright"])  # [E, runs]
        hold = _live_mean(held.double(), alive)
        live_end = alive[-1]
        held_tail = held[tail].double().mean(0)  # per run: fraction of the tail episodes held
        summary["settings"][name] = {
            "algo": a.algo,
            "rbf": list(a.rbf),
            "velocity_scale": cfg.velocity_scale if a.velocity_scale is None else a.velocity_scale,
            "final_average_reward": _nanmean(mean[tail]),
            "final_median_reward": _median_run(reward[tail], live_end),
            "final_rotations": _nanmean(_live_mean(res["rotations"].double(), alive)[tail]),
            "diverged": int((res["diverged_at"] >= 0).sum()),
            "divergence_rate": float((res["diverged_at"] >= 0).double().mean()),
            "final_hidden_units": float(res["hidden"][-1].double().mean()),
            "final_criterion": _nanmean(_live_mean(res["criterion"], alive)[tail]),
            "final_hold_fraction": _nanmean(hold[tail]),
            "swing_up_runs": int(((held_tail >= 0.5) & live_end).sum()),
            "live_runs": int(live_end.sum()),
            **_stability_summary(cfg, a, res),
            "wall_time_s": round(wall, 1),
            "population": "+".join(next(g for g in group_settings(cfg.algos) if name in g)),
        }
        rot = _live_mean(res["rotations"].double(), alive)
        hid = res["hidden"].double().mean(-1)
        crit = _live_mean(res["criterion"], alive)
        std = _live_std(reward, alive)
        gain = _live_median(res["gain_peak"], alive)
        over = _live_mean(res["overshoot"], alive)
        dnorm = _live_median(res["direction_norm"], alive)
        fnorm = _live_median(res["fisher_norm"], alive)
        for e in range(reward.shape[0]):
            rows.append(
                [
                    name,
                    a.algo,
                    e + 1,
                    f"{mean[e]:.6f}",
                    f"{std[e]:.6f}",
                    f"{rot[e]:.4f}",
                    int(alive[e].sum()),
                    f"{hid[e]:.3f}",
                    f"{crit[e]:.6g}",
                    f"{hold[e]:.4f}",
                    f"{gain[e]:.6g}",
                    f"{over[e]:.6g}",
                    f"{dnorm[e]:.6g}",
                    f"{fnorm[e]:.6g}",
                ]
            )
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


def _live_mean(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Mean over the live runs per episode ``[E]`` (NaN entries skipped; NaN when none)."""
    x = x.double()
    use = alive & torch.isfinite(x)
    n = use.sum(-1)
    s = torch.where(use, x, 0.0).sum(-1)
    return torch.where(n > 0, s / n.clamp_min(1), math.nan)


def _live_median(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Median over the live runs per episode ``[E]`` (NaN entries skipped; NaN when none)."""
    return torch.where(alive, x.double(), math.nan).nanmedian(-1).values


#: what the summaries count as a diverged run (module docstring, *Divergence*).
DIVERGENCE_CRITERION = (
    "after a policy step, theta not finite or some |theta_i| > theta_limit, or the loss's "
    "direction not finite"
)


def _stability_summary(cfg: PendulumConfig, a: PendulumAlgoConfig, res: dict) -> dict:
    """The setting's stability options and diagnostics over its live episodes after the
    warm-up: the largest and the median episode peak of the ŵ recursion's uncapped gain, the
    share of those episodes whose peak exceeded 2, the share of steps above 2, and the median
    over the live runs at the end of ‖direction‖ and of its Fisher length."""
    learn = torch.arange(res["reward"].shape[0]) >= cfg.warmup_episodes
    live = res["alive"] & learn.unsqueeze(-1)
    peaks = res["gain_peak"][live]
    peaks = peaks[torch.isfinite(peaks)]

    def num(x: torch.Tensor) -> float | None:
        x = x[torch.isfinite(x)]
        return float(x.median()) if x.numel() else None

    end = res["alive"][-1]
    return {
        "max_gain": a.max_gain,
        "max_fisher_norm": a.max_fisher_norm,
        "divergence_criterion": f"{DIVERGENCE_CRITERION} (theta_limit = {cfg.theta_limit:g})",
        "gain_peak_max": float(peaks.max()) if peaks.numel() else None,
        "gain_peak_median": num(peaks),
        "overshoot_episodes": float((peaks > 2.0).double().mean()) if peaks.numel() else None,
        "overshoot_steps": _nanmean(res["overshoot"][live]),
        "final_direction_norm_median": num(res["direction_norm"][-1][end]),
        "final_fisher_norm_median": num(res["fisher_norm"][-1][end]),
    }


def _live_std(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    m = _live_mean(x, alive).unsqueeze(-1)
    return _live_mean((x.double() - m) ** 2, alive).sqrt()


def _nanmean(x: torch.Tensor) -> float | None:
    v = x[torch.isfinite(x)]
    return float(v.mean()) if v.numel() else None


def _median_run(reward: torch.Tensor, live: torch.Tensor) -> float | None:
    """Median over the ``live [runs]`` runs of each run's mean of ``reward [E, runs]`` (the
    midpoint of the two middle runs for an even count; ``None`` when no run is live). A run
    that diverges passes through episodes of fast spinning (average reward near −5 under 5π)
    before the θ bound stops it, which moves the live runs' mean by several tenths with one
    run; the median does not follow it."""
    per_run = reward.double().mean(0)[live]
    per_run = per_run[torch.isfinite(per_run)]
    return float(per_run.quantile(0.5)) if per_run.numel() else None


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
        axes[0].plot(ep, _live_mean(res["reward"], alive).numpy(), label=label, lw=1.2)
        axes[1].plot(ep, _live_mean(res["rotations"].double(), alive).numpy(), lw=1.2)
        i = 2
        if show_hidden:
            axes[i].plot(ep, res["hidden"].double().mean(-1).numpy(), lw=1.2)
            i += 1
        if show_crit:
            axes[i].plot(ep, _live_mean(res["criterion"], alive).numpy(), lw=1.2)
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
