"""Populations of episodic learners (the pendulum figures, thesis §3.2.5, §3.3.3, §3.4.3).

A population is ``R`` independent learners, each with its own pendulum of a
:class:`~torchrl_nsg.envs.PendulumSwingUpEnv` batch ``[R]``, trained per step
(:func:`~torchrl_nsg.training.run_online`, one call per episode). :class:`EpisodeStats` is the
per-step bookkeeping (episode sums, the upright streak, the ŵ gain diagnostics, the divergence
stop), :func:`run_episodes` the episode loop with its per-episode records and checkpoints, and
``live_*`` the reductions over the learners still live in an episode.

The measures of one run's finished episodes (:func:`curve`, :func:`frames_to_threshold`,
:func:`final_return`; ``res`` is anything with ``episode_frames [E]``, the frame at which each
episode ended, increasing, and ``episode_returns [E]``, as
:func:`~torchrl_nsg.training.train_online` counts them) and :func:`mean_se` over seeds serve the
deep-policy benchmark.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import torch

from torchrl_nsg._io import atomic_save, check_checkpoint, load_checkpoint, load_module_state
from torchrl_nsg._tracing import host_any
from torchrl_nsg.envs import PendulumSwingUpEnv
from torchrl_nsg.modules import HiddenUnitAdjuster
from torchrl_nsg.objectives import ExtendedNTDLoss, NTDLoss
from torchrl_nsg.objectives.common import StreamingLoss
from torchrl_nsg.training import run_online

__all__ = [
    "DIAGNOSTICS",
    "RECORDS",
    "EpisodeStats",
    "curve",
    "diagnostics_summary",
    "final_return",
    "frames_to_threshold",
    "live_mean",
    "live_median",
    "live_std",
    "mean_se",
    "median_run",
    "nanmean",
    "run_episodes",
]

#: the entries of a population's checkpoint (:func:`run_episodes`)
SAVED = (
    "step", "config_hash", "loss", "adjuster", "env", "alive", "diverged_at", "good", "records",
    "rng", "train_seconds",
)  # fmt: skip
RECORDS = ("reward", "rotations", "alive", "hidden", "criterion", "upright")
#: per-episode diagnostics of the estimators' stability (docs/design.md, *Stability options*).
DIAGNOSTICS = ("gain_peak", "overshoot", "direction_norm", "fisher_norm")


class EpisodeStats(torch.nn.Module):
    """The per-step bookkeeping of :func:`run_episodes`, as run_online's ``step_hook`` (tensor
    ops only, so that compiled chunks trace it): the episode's reward and ĉ sums and upright
    streak (steps with cos x > ``cos_hold``, x the pendulum's angle, observation
    ``[ẋ, sin x, cos x]``), and (``learn`` on, after the warm-up) the divergence check:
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


class _AdjusterStepHook(torch.nn.Module):
    """:func:`run_episodes`' step hook for an Algorithm 3 population in compiled chunks: the
    :class:`EpisodeStats` step, then the adjuster's running sum c := c + |B̂(s_t)| of the live
    learners after the warm-up (:meth:`~torchrl_nsg.modules.HiddenUnitAdjuster.accumulate`,
    the value the eager per-step hook passes to ``step``: ĉ for a live learner, 0 for a stopped
    one, ``[R]``), tensor ops only. The block ends' decisions run on the host between chunks
    (run_online's ``on_chunk``)."""

    def __init__(self, stats: EpisodeStats, adjuster: HiddenUnitAdjuster) -> None:
        super().__init__()
        self.stats, self.adjuster = stats, adjuster

    def forward(self, tr) -> torch.Tensor:
        new = self.stats(tr)
        b, c = self.stats._buffers, self.adjuster._buffers["c"]
        live = b["alive"] & b["learn"]  # in the warm-up c + 0 = c: the eager hook does not step
        self.adjuster.accumulate(torch.where(live, b["criterion"], 0.0).to(c.dtype))
        return new


def _adjuster_hooks(
    stats: EpisodeStats,
    adjuster: HiddenUnitAdjuster,
    policy,
    *,
    compile: bool,
    chunk: int,
    episode_steps: int,
) -> tuple:
    """``(step_hook, on_step, on_chunk, compiled)`` of :func:`run_episodes` for an Algorithm 3
    population: the adjuster adds hidden units per learner from the step's criterion ĉ, for the
    live learners (``stats.alive``) of a learning episode (``stats.learn``).

    Eagerly, ``on_step`` does it per step (:meth:`~torchrl_nsg.modules.HiddenUnitAdjuster.step`,
    a host decision). Under ``compile`` its state changes only by c := c + |B̂| between block
    ends, so the chunks' step hook accumulates c in the graph (:class:`_AdjusterStepHook`) and
    the decision (and the new units) runs on the host after the chunk that ends a block
    (run_online's ``on_chunk``; :meth:`~torchrl_nsg.modules.HiddenUnitAdjuster.advance`): the
    same additions and decisions as the eager per-step hook on the same criteria, and a unit
    added at a block end acts from the next step, as eagerly. That needs every block end to be
    a chunk's last step: ``k`` (``adjuster.k``) and ``episode_steps`` multiples of ``chunk``
    (and the adjuster's step count too, as it is when it starts at 0); otherwise such a
    population runs eagerly, with its per-step host decision (e.g. k = 1000, 1000-step
    episodes and chunks of 8 compile; k = 5 or 10-step episodes do not)."""
    alive = stats.alive
    compiled = (
        compile
        and adjuster.k % chunk == 0
        and episode_steps % chunk == 0
        and bool((adjuster.t % chunk == 0).all())
    )
    if compiled:

        def on_chunk(t: int, n: int) -> None:
            if bool(stats.learn):
                add = adjuster.advance(n) & alive
                if bool(add.any()):
                    adjuster.apply(policy, add)

        return _AdjusterStepHook(stats, adjuster), None, on_chunk, True

    def on_step(t: int, tr) -> None:
        if bool(stats.learn):
            add = adjuster.step(torch.where(alive, stats.criterion, 0.0)) & alive
            if bool(add.any()):
                adjuster.apply(policy, add)

    return stats, on_step, None, False


def run_episodes(
    env: PendulumSwingUpEnv,
    loss: StreamingLoss,
    alpha_theta: torch.Tensor,
    stats: EpisodeStats,
    *,
    episodes: int,
    warmup_episodes: int,
    adjuster: HiddenUnitAdjuster | None = None,
    checkpoint: Path | None = None,
    config_hash: str | None = None,
    resume: bool = True,
    checkpoint_every: int = 0,
    compile: bool = False,
    chunk: int = 8,
    progress: bool = False,
    desc: str | None = None,
) -> dict[str, torch.Tensor]:
    """Train a population of learners on their pendulums for ``episodes`` episodes of
    ``env.episode_steps`` per-step updates (:func:`~torchrl_nsg.training.run_online`, θ := θ +
    α_θ·direction with ``alpha_theta [R]`` one per learner; α = 0 in the first
    ``warmup_episodes``, and for a learner ``stats`` has stopped). ``adjuster`` (Algorithm 3)
    adds hidden units per learner from the step's criterion ĉ after the warm-up; ``compile``
    runs each episode as run_online's compiled chunks of ``chunk`` steps.

    Algorithm 3 under ``compile`` runs in chunks when its blocks end on chunk ends, eagerly
    otherwise (:func:`_adjuster_hooks`).

    Every ``checkpoint_every`` episodes (and at the end) the whole state (loss with its
    policy and critics, adjuster, env, the stop bookkeeping, records, the global RNG, the
    training time so far) is saved atomically to ``checkpoint`` bound to ``config_hash``; with
    ``resume`` a run restarts from there (:mod:`torchrl_nsg._io`'s checks: another config, a
    longer saved run, a truncated or foreign file is refused) and gives the results of an
    uninterrupted one.

    Returns per-episode records ``[episodes, R]``: ``reward``
    (the episode's average reward), ``rotations``, ``alive`` (not diverged during or before it),
    ``hidden`` (active units at its end), ``criterion`` (mean |B̂(s_t)| over it; NaN without B̂),
    ``upright`` (steps at the episode's end during which cos x has stayed above
    ``stats.cos_hold`` without interruption: 0 if it is not upright at the last step), the
    stability diagnostics ``gain_peak`` (the episode's largest uncapped gain of the ŵ
    recursion, :class:`EpisodeStats`), ``overshoot`` (the share of its steps with that gain
    above 2), ``direction_norm`` (‖direction‖ at its end) and ``fisher_norm`` (the running
    ‖direction‖_F̂ at its end; NaN unless the loss bounds it), ``diverged_at`` ``[R]`` (episode
    of divergence, −1 if never) and ``train_seconds`` (0-d: the training time, summed over the
    processes that resumed it)."""
    policy = loss.actor_network
    R, dtype = stats.alive.shape[0], policy.theta.dtype
    rec: dict[str, list[torch.Tensor]] = {k: [] for k in (*RECORDS, *DIAGNOSTICS)}
    start, trained_s = 0, 0.0
    if checkpoint is not None and resume and checkpoint.exists():
        state = load_checkpoint(checkpoint, SAVED)
        check_checkpoint(state, config_hash, episodes)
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
                "config_hash": config_hash,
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
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, initial=start, desc=desc, leave=False, mininterval=1.0)
    T = env.episode_steps
    hook, on_step, on_chunk, compiled = stats, None, None, compile
    if adjuster is not None:
        hook, on_step, on_chunk, compiled = _adjuster_hooks(
            stats, adjuster, policy, compile=compile, chunk=chunk, episode_steps=T
        )
    for episode in range(start, episodes):
        learn = episode >= warmup_episodes
        stats.begin(episode, learn)
        lr = alpha_theta * alive if learn else torch.zeros_like(alpha_theta)
        run_online(
            env, loss, steps=T, lr=lr, step_hook=hook, on_step=on_step, on_chunk=on_chunk,
            compile=compiled, chunk=chunk,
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
        if checkpoint_every and (episode + 1) % checkpoint_every == 0:
            save(episode + 1)
    if start < episodes:  # a finished population that was only read is not rewritten
        save(episodes)
        trained_s += time.perf_counter() - t0
    if bar is not None:
        bar.close()
    out = {k: torch.stack(v) for k, v in rec.items()}
    out["diverged_at"] = stats.diverged_at.clone()
    out["train_seconds"] = torch.tensor(trained_s)
    return out


def live_mean(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Mean over the live runs per episode ``[E]`` (NaN entries skipped; NaN when none)."""
    x = x.double()
    use = alive & torch.isfinite(x)
    n = use.sum(-1)
    s = torch.where(use, x, 0.0).sum(-1)
    return torch.where(n > 0, s / n.clamp_min(1), math.nan)


def live_median(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Median over the live runs per episode ``[E]`` (NaN entries skipped; NaN when none)."""
    return torch.where(alive, x.double(), math.nan).nanmedian(-1).values


#: what the summaries count as a diverged run (module docstring, *Divergence*).
def live_std(x: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Standard deviation (population, 1/n) over the live runs per episode ``[E]``."""
    m = live_mean(x, alive).unsqueeze(-1)
    return live_mean((x.double() - m) ** 2, alive).sqrt()


def nanmean(x: torch.Tensor) -> float | None:
    """Mean of the finite entries of ``x`` (``None`` when there are none)."""
    v = x[torch.isfinite(x)]
    return float(v.mean()) if v.numel() else None


def median_run(reward: torch.Tensor, live: torch.Tensor) -> float | None:
    """Median over the ``live [runs]`` runs of each run's mean of ``reward [E, runs]`` (the
    midpoint of the two middle runs for an even count; ``None`` when no run is live). A run
    that diverges passes through episodes of fast spinning (average reward near −5 under 5π)
    before the θ bound stops it, which moves the live runs' mean by several tenths with one
    run; the median does not follow it."""
    per_run = reward.double().mean(0)[live]
    per_run = per_run[torch.isfinite(per_run)]
    return float(per_run.quantile(0.5)) if per_run.numel() else None


def diagnostics_summary(records: dict[str, torch.Tensor], warmup_episodes: int) -> dict:
    """The stability diagnostics of :func:`run_episodes`' ``records`` over the live episodes
    after ``warmup_episodes``: the largest and the median episode peak of the ŵ recursion's
    uncapped gain, the share of those episodes whose peak exceeded 2, the share of steps above
    2, and the median over the live runs at the end of ‖direction‖ and of its Fisher length
    (``None`` where nothing finite was recorded)."""
    learn = torch.arange(records["reward"].shape[0]) >= warmup_episodes
    live = records["alive"] & learn.unsqueeze(-1)
    peaks = records["gain_peak"][live]
    peaks = peaks[torch.isfinite(peaks)]

    def num(x: torch.Tensor) -> float | None:
        x = x[torch.isfinite(x)]
        return float(x.median()) if x.numel() else None

    end = records["alive"][-1]
    return {
        "gain_peak_max": float(peaks.max()) if peaks.numel() else None,
        "gain_peak_median": num(peaks),
        "overshoot_episodes": float((peaks > 2.0).double().mean()) if peaks.numel() else None,
        "overshoot_steps": nanmean(records["overshoot"][live]),
        "final_direction_norm_median": num(records["direction_norm"][-1][end]),
        "final_fisher_norm_median": num(records["fisher_norm"][-1][end]),
    }


# ----- measures of one run's finished episodes ----------------------------------------------
def curve(res: Any, grid: torch.Tensor, window: int) -> torch.Tensor:
    """Mean return of the last ``window`` episodes finished by each frame of ``grid [K]``
    (NaN before the first episode) ``[K]``."""
    out = torch.full(grid.shape, math.nan, dtype=torch.float64)
    n = torch.searchsorted(res.episode_frames, grid, right=True)  # episodes finished by then
    csum = torch.cat([torch.zeros(1, dtype=torch.float64), res.episode_returns.cumsum(0)])
    for k, m in enumerate(n.tolist()):
        if m:
            lo = max(0, m - window)
            out[k] = (csum[m] - csum[lo]) / (m - lo)
    return out


def frames_to_threshold(res: Any, threshold: float, window: int) -> int | None:
    """First episode end at which the mean of the last ``window`` returns is ≥ ``threshold``
    (``None``: never)."""
    r = res.episode_returns
    csum = torch.cat([torch.zeros(1, dtype=torch.float64), r.cumsum(0)])
    for m in range(1, r.numel() + 1):
        lo = max(0, m - window)
        if (csum[m] - csum[lo]) / (m - lo) >= threshold:
            return int(res.episode_frames[m - 1])
    return None


def final_return(res: Any, window: int) -> float:
    """Mean return of the last ``window`` finished episodes (NaN if none)."""
    r = res.episode_returns
    return float(r[-window:].mean()) if r.numel() else math.nan


def mean_se(x: list[float]) -> tuple[float, float]:
    """Mean and standard error of the non-NaN entries of ``x`` (NaN, NaN when none; s.e. NaN for
    one)."""
    t = torch.tensor([v for v in x if not math.isnan(v)], dtype=torch.float64)
    if t.numel() == 0:
        return math.nan, math.nan
    se = float(t.std() / math.sqrt(t.numel())) if t.numel() > 1 else math.nan
    return float(t.mean()), se
