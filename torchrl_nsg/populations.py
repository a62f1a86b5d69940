"""Populations of learners on finite MDPs: sampled chains, per-step and slice runs with the
exact R(θ) of every learner recorded, and the grids and curve statistics of the figures.

A population is a leading batch dim ``[N]`` (or ``[*pop]``) of every policy, loss, env and MDP
tensor (docs/design.md, *Population convention*); each learner may have its own MDP
(``P, R [N, S, A, S]``). The runners are :func:`~torchrl_nsg.training.run_online` (per step)
and :func:`~torchrl_nsg.training.train_online` (the TorchRL face on env slices).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from torchrl_nsg.envs import FiniteMDP, FiniteMDPEnv, make_mdp
from torchrl_nsg.exact import (
    analyze,
    average_reward,
    policy_chain,
    reward_range,
    stationary_distribution,
)
from torchrl_nsg.modules import FinitePolicy, SigmoidPolicy
from torchrl_nsg.objectives import ExactLSD, LogitBox, RecordingLoss, SplitHalfIota, build_loss
from torchrl_nsg.objectives.common import StreamingLoss
from torchrl_nsg.objectives.exact_lsd import lsd_relative_error
from torchrl_nsg.training import (
    ContinuingChains,
    PopulationSGD,
    StopRun,
    run_online,
    train_online,
)

__all__ = [
    "at_marks",
    "boxed_population",
    "checkpoints",
    "env_population",
    "env_slices",
    "exact_boxed_reward",
    "exact_metric_curves",
    "exact_reward",
    "first_crossing",
    "first_success",
    "nan_stats",
    "per_setting",
    "plateau_extent",
    "quartiles",
    "record_grid",
    "run_population",
    "simulate_chains",
    "split_settings",
    "steps_to_threshold",
    "success_and_pe",
    "train_population",
    "transitions",
    "weighted_slope",
]


def env_slices(env: FiniteMDPEnv, policy: FinitePolicy, T: int = 1) -> Iterator[TensorDictBase]:
    """Endless slices ``[*batch, T]`` of the env's chains under the current policy (held fixed
    within a slice, sampled with the global torch RNG); consecutive slices continue the chains.
    T = 1 is the thesis's per-step update through the TorchRL face (the same numbers as
    :func:`~torchrl_nsg.training.run_online`, which the figures use)."""
    td = env.reset()
    while True:
        steps = []
        with torch.no_grad():
            for _ in range(T):
                td = env.step(policy(td))
                steps.append(td)
                td = step_mdp(td, keep_other=False)
        yield torch.stack(steps, -1)


def record_grid(steps: int, n_records: int) -> list[int]:
    """Increasing step grid ``0 = t_0 < ... < t_K = steps``, geometric from step 1 (at most
    ``n_records + 1`` points)."""
    pts = {0, steps}
    for k in range(n_records):
        pts.add(round(steps ** (k / max(n_records - 1, 1))))
    return sorted(p for p in pts if 0 <= p <= steps)


def first_crossing(steps: torch.Tensor, r: torch.Tensor, threshold: float) -> int | None:
    """First recorded step with ``r > threshold`` (``r [K]``), ``None`` if never."""
    hit = (r > threshold).nonzero()
    return int(steps[hit[0, 0]]) if hit.numel() else None


def plateau_extent(curve: torch.Tensor) -> torch.Tensor:
    """Plateau extent PE = Σ_t |R(θ_{t+1}) − 2R(θ_t) + R(θ_{t−1})| (thesis ch. 5.5.2) of
    ``curve[K, ...]`` (recorded values; with ``record_every > 1`` it is the PE of the subsampled
    curve) -> ``[...]``."""
    if curve.shape[0] < 3:
        return torch.zeros(curve.shape[1:], dtype=curve.dtype)
    return (curve[2:] - 2 * curve[1:-1] + curve[:-2]).abs().sum(0)


def exact_reward(policy: FinitePolicy, mdp: FiniteMDP) -> Callable[[], torch.Tensor]:
    """A function of no arguments that returns the exact average reward R(θ) (eq 2.1)
    ``[*pop]`` of every learner's own MDP (``mdp.P, mdp.R [*pop, S, A, S]``, ``mdp.features``)
    at the policy's current θ, without gradient tracking.

    Examples:
        >>> from torchrl_nsg.envs import three_state
        >>> from torchrl_nsg.modules import SigmoidPolicy
        >>> reward = exact_reward(SigmoidPolicy(2), three_state())
        >>> round(reward().item() * 35, 9)  # R(θ = 0) = 32/35
        32.0
    """

    def reward() -> torch.Tensor:
        with torch.no_grad():
            pi, _ = policy.table(mdp.features)
            return average_reward(mdp.P, mdp.R, pi)

    return reward


def train_population(
    loss: StreamingLoss,
    policy: FinitePolicy,
    env: FiniteMDPEnv,
    mdp: FiniteMDP,
    alpha_theta: float | torch.Tensor,
    grid: Sequence[int],
    progress: bool = False,
    desc: str | None = None,
    buffers: tuple[str, ...] = (),
    max_abs_theta: float | None = 1e3,
    pre_steps: int = 0,
    on_step: Callable | None = None,
    compile: bool = False,
) -> dict[str, torch.Tensor]:
    """Per-step training (θ := θ + α_θ·direction after every transition, ``alpha_theta`` one
    number or one per learner ``[*pop]``) through :func:`~torchrl_nsg.training.run_online`,
    with the exact R(θ) of every learner's MDP and θ recorded on ``grid``.

    ``pre_steps`` > 0 first runs that many transitions with α = 0 (a pre-learning period: the
    estimators' statistics fill up, θ stays; ch. 4.4.2), the chains continuing into the run
    proper, whose steps (and ``grid``) count from its end. ``on_step`` is run_online's (called
    after each update of the run proper); ``compile`` runs the run proper as run_online's
    compiled chunks (not with ``on_step``; the numbers are a compiled run's, not the eager
    run's, see :func:`~torchrl_nsg.training.run_online`).

    Returns ``step [K]``, ``average_reward [K, *pop]``, ``theta [K, *pop, d]``, for each name
    in ``buffers`` that attribute of ``loss`` (e.g. ``"w"``, NTD's ŵ) ``[K, *pop, ...]``, and
    ``diverged [*pop]`` (a non-finite direction, or some |θ_i| > ``max_abs_theta`` at a grid
    point: that learner stopped there)."""

    record = {"average_reward": exact_reward(policy, mdp), "theta": lambda: policy.theta}
    record.update({k: (lambda k=k: getattr(loss, k)) for k in buffers})
    pre_diverged = None
    if pre_steps:
        env = ContinuingChains(env)
        pre = run_online(env, loss, steps=int(pre_steps), lr=0.0, record={}, final_record=False)
        pre_diverged = pre["diverged"]
    out = run_online(
        env,
        loss,
        steps=int(grid[-1]),
        lr=alpha_theta,
        record=record,
        record_every=list(grid),
        max_abs_theta=max_abs_theta,
        progress=progress,
        desc=desc,
        on_step=on_step,
        compile=compile,
    )
    if pre_diverged is not None:
        out["diverged"] = out["diverged"] | pre_diverged
    return out


def run_population(
    loss: torch.nn.Module,
    policy: FinitePolicy,
    env: FiniteMDPEnv,
    mdp: FiniteMDP,
    alpha: float | torch.Tensor,
    *,
    updates: int,
    every: int,
    slice_len: int = 1,
    pre_steps: int = 0,
    progress: bool = False,
    desc: str | None = None,
    on_step: Callable | None = None,
    after_step: Callable[[], None] | None = None,
) -> dict[str, torch.Tensor]:
    """One population of learners on their own MDPs (``mdp`` batch ``[N]``): a pre-learning
    period of ``pre_steps`` env steps with α = 0, then ``updates`` updates at rate ``alpha``,
    with the exact R(θ) of each learner's own MDP recorded every ``every`` updates.

    ``slice_len = 1``: per step on :func:`~torchrl_nsg.training.run_online` (through
    :func:`train_population`; ``alpha`` one number or one per learner ``[N]``; ``on_step`` is
    run_online's). ``slice_len = T > 1``: the TorchRL face, :func:`~torchrl_nsg.training.
    train_online` on env slices ``[N, T]`` (:func:`env_slices`, the policy held fixed within
    a slice; pre-learning ``ceil(pre_steps / T)`` slices) with ``SGD(lr=alpha)``, the loss
    wrapped in a :class:`~torchrl_nsg.objectives.RecordingLoss` and ``after_step`` run after
    each optimizer step. Both draw the actions from torch's global RNG and the chains from
    the env's generator, so at T = 1 they agree to rounding.

    Returns ``step [K]`` (env steps since pre-learning: updates × T), ``average_reward
    [K, N]`` (the last row after the final update) and ``diverged [N]`` (a non-finite
    direction or reward)."""
    reward = exact_reward(policy, mdp)
    if slice_len == 1:
        grid = [*range(0, updates, every), updates]
        res = train_population(
            loss,
            policy,
            env,
            mdp,
            alpha,
            grid,
            progress=progress,
            desc=desc,
            max_abs_theta=None,
            pre_steps=pre_steps,
            on_step=on_step,
        )
        r = res["average_reward"]
        return {
            "step": res["step"],
            "average_reward": r,
            "diverged": res["diverged"] | ~torch.isfinite(r).all(0),
        }
    data = env_slices(env, policy, slice_len)
    pre = math.ceil(pre_steps / slice_len)
    if pre:
        train_online(
            loss, torch.optim.SGD(policy.parameters(), lr=0.0), steps=pre, data=data, record=()
        )
    out = train_online(
        RecordingLoss(loss, {"average_reward": reward}, every=every, after_step=after_step),
        torch.optim.SGD(policy.parameters(), lr=alpha),
        steps=updates,
        data=data,
        record=("average_reward", "diverged"),
        record_every=every,
        progress=progress,
        desc=desc,
    )
    r = torch.cat([out["average_reward"], reward().unsqueeze(0)])
    return {
        "step": torch.cat([out["step"], torch.tensor([updates])]) * slice_len,
        "average_reward": r,
        "diverged": out["diverged"].any(0) | ~torch.isfinite(r).all(0),
    }


def simulate_chains(
    P: torch.Tensor, pi: torch.Tensor, steps: int, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """One chain per run: ``P [N, S, A, S]``, ``pi [N, S, A]`` -> states ``[N, steps+1]``,
    actions ``[N, steps]`` (int64); s₀ ~ the stationary distribution of each run."""
    N = P.shape[0]
    ar = torch.arange(N)
    d = stationary_distribution(policy_chain(P, pi))
    u = torch.rand(N, 2 * steps + 1, generator=gen, dtype=P.dtype)
    states = torch.empty(N, steps + 1, dtype=torch.long)
    actions = torch.empty(N, steps, dtype=torch.long)
    s = (u[:, :1] > d.cumsum(-1)[:, :-1]).sum(-1)
    cpi, cP = pi.cumsum(-1), P.cumsum(-1)
    states[:, 0] = s
    for t in range(steps):
        a = (u[:, 1 + 2 * t, None] > cpi[ar, s, :-1]).sum(-1)
        s = (u[:, 2 + 2 * t, None] > cP[ar, s, a, :-1]).sum(-1)
        actions[:, t] = a
        states[:, t + 1] = s
    return states, actions


def transitions(
    features: torch.Tensor,
    score: torch.Tensor,
    states: torch.Tensor,
    actions: torch.Tensor,
    R: torch.Tensor | None = None,
) -> TensorDict:
    """TensorDict ``[N, T]`` of transitions: ``observation``, ``("next", "observation")``
    (``features [N, S, e]``), ``action``, ``score`` (from ``score [N, S, A, d]``) and, when
    ``R [N, S, A, S]`` is given, ``("next", "reward") [N, T, 1]``."""
    N, T = actions.shape
    ar = torch.arange(N)[:, None]
    s, s1 = states[:, :-1], states[:, 1:]
    data = {
        "observation": features[ar, s],
        ("next", "observation"): features[ar, s1],
        "action": actions,
        "score": score[ar, s, actions],
    }
    if R is not None:
        data["next", "reward"] = R[ar, s, actions, s1].unsqueeze(-1)
    return TensorDict(data, batch_size=[N, T])


def at_marks(
    td: TensorDict,
    marks: Sequence[int],
    update: Callable[[TensorDict], Any],
    read: Callable[[Any], torch.Tensor],
) -> torch.Tensor:
    """Feed ``td [N, T]`` to ``update`` (a critic's ``update``, a loss) in the consecutive
    slices ``td[:, t_{k−1}:t_k]`` that end at each of ``marks`` (t_0 = 0), and stack
    ``read(update's result)`` after each: ``[K, ...]``."""
    out, t0 = [], 0
    for t in marks:
        out.append(read(update(td[:, t0:t])))
        t0 = t
    return torch.stack(out)


def checkpoints(steps: int, n: int) -> list[int]:
    """Up to ``n`` distinct, roughly log-spaced step counts in ``[1, steps]``, ending at
    ``steps``."""
    if n == 1:
        return [steps]
    pts = {max(1, round(math.exp(math.log(steps) * k / (n - 1)))) for k in range(n)}
    return sorted(pts | {steps})


def exact_metric_curves(
    P: torch.Tensor,
    R: torch.Tensor,
    features: torch.Tensor,
    theta0: torch.Tensor,
    metric: str,
    lr: float | torch.Tensor,
    steps: int,
    *,
    step_rule: str = "metric_length",
    logit_bound: float = 50.0,
    monotone: bool = True,
    saturation: str = "project",
    compact: bool = True,
) -> tuple[torch.Tensor, dict[str, float]]:
    """One population of exact-metric learners θ := θ + α G(θ)⁺∇R(θ) (eq 5.2, thesis ch. 5.5;
    :class:`~torchrl_nsg.objectives.ExactMetricLoss` with ``metric``, ``step_rule``,
    ``logit_bound``, ``monotone``, ``saturation``) on sigmoid policies: ``P, R [N, S, 2, S]``,
    ``features [N, S, S]``, ``theta0 [N, S]``, ``lr`` scalar or ``[N]``. Returns the curves
    R(θ_t) ``[steps + 1, N]`` and counters (``wall_time_s``, ``rejected_steps``, ``diverged``,
    ``frozen``).

    The loop is the one of :func:`torchrl_nsg.training.train_online` (forward, SGD step,
    ``after_step``) with one addition, ``compact``: a learner whose step left θ exactly unchanged
    (every logit at the bound and pushed outward, a rejected line-search step, a diverged learner)
    is at a fixed point of its deterministic update, so its R stays R(θ_t) at every later step;
    it is recorded as such and dropped from the population when a quarter of the population has
    stopped (the loss is rebuilt on the others, line-search cache included). The curves are those
    of the plain loop to rounding, not bit for bit in general: a learner's arithmetic does not
    depend on the other learners' values, but the exact layer's reductions over the
    batch-innermost layout (GTH's sums) round differently for another population size, so a
    learner's last bits change when the batch shrinks. Where the update is chaotic (the thesis
    protocol at large α, pseudo-Newton near its eigenvalue floor) such a change grows to an O(1)
    difference in θ within tens of steps, as any rounding change does (θ₀·(1 + 1e-15) moves
    pseudo-Newton's θ by 10–200 % relative in 50 steps at |S| = 10–40); the study's statistics
    over 900 MDPs are unaffected beyond their standard errors. tests/test_fig5_3.py checks the
    two loops agree at |S| = 4 (bit for bit under the thesis protocol, to 1e-13 with the line
    search)."""
    N, S = theta0.shape
    lr_all = torch.as_tensor(lr, dtype=torch.float64).expand(N).clone()
    curve = torch.empty(steps + 1, N, dtype=torch.float64)
    alive = torch.arange(N)
    totals = {"rejected_steps": 0, "diverged": 0, "frozen": 0}
    kw = dict(
        metric=metric,
        step_rule=step_rule,
        logit_bound=logit_bound,
        monotone=monotone,
        saturation=saturation,
    )

    def build(idx: torch.Tensor, theta: torch.Tensor):
        policy = SigmoidPolicy(S, population_shape=(len(idx),), theta0=theta)
        loss = build_loss("exact_metric", policy, P[idx], R[idx], features[idx], **kw)
        return policy, loss, PopulationSGD(policy.parameters(), lr_all[idx])

    t0 = time.perf_counter()
    policy, loss, opt = build(alive, theta0)
    stopped = torch.zeros(N, dtype=torch.bool)  # at a fixed point, still in the population
    for t in range(steps):
        out = loss()
        R_t = out["average_reward"].detach()
        curve[t, alive] = R_t
        opt.zero_grad(set_to_none=True)
        out["loss_actor"].backward()
        before = policy.theta.detach().clone()
        opt.step()
        loss.after_step()
        if not compact:
            continue
        fixed = (policy.theta.detach() == before).all(-1) | loss.diverged
        new = fixed & ~stopped[alive]
        if bool(new.any()):
            idx = alive[new]
            curve[t + 1 :, idx] = R_t[new].unsqueeze(0)
            stopped[idx] = True
        if int(stopped[alive].sum()) * 4 >= len(alive) and t + 1 < steps:
            keep = ~stopped[alive]
            totals["rejected_steps"] += int(loss.rejected_steps[~keep].sum())
            totals["diverged"] += int(loss.diverged[~keep].sum())
            totals["frozen"] += int((~keep).sum())
            if not bool(keep.any()):
                alive = alive[:0]
                break
            cache = loss._cache
            alive = alive[keep]
            policy, loss, opt = build(alive, policy.theta.detach()[keep].clone())
            if cache is not None:
                loss._cache = (cache[0][keep].clone(), cache[1][keep].clone())
    if len(alive):
        with torch.no_grad():
            out = loss()
        live = ~stopped[alive]
        curve[steps, alive[live]] = out["average_reward"].detach()[live]
        totals["rejected_steps"] += int(loss.rejected_steps.sum())
        totals["diverged"] += int(out["diverged"].sum())
        totals["frozen"] += int(stopped[alive].sum())
    info = {"wall_time_s": time.perf_counter() - t0, **totals}
    return curve, info


def exact_boxed_reward(
    name: str, mdp: FiniteMDP, alpha: float, steps: int, safe: LogitBox
) -> torch.Tensor:
    """The exact-model counterpart of a boxed learner: θ := θ + α w with the exact ``name`` ∈
    {``"nsg"``, ``"kakade_npg"``} direction of :func:`~torchrl_nsg.exact.analyze` (F_sa⁺∇R,
    F̄_a⁺∇R) on a sigmoid policy ``[N]`` for ``steps`` steps from ``mdp.theta0``, each step
    followed by ``safe`` (:meth:`~torchrl_nsg.objectives.LogitBox.apply`, the exact metric as
    the active set's); returns the exact R(θ_T) ``[N]``."""

    keys = {"nsg": "fisher_state_action", "kakade_npg": "fisher_action"}
    if name not in keys:
        raise ValueError(f"name: must be one of {list(keys)}, got {name!r}")
    N, S = mdp.P.shape[0], mdp.n_states
    policy = SigmoidPolicy(S, population_shape=(N,), theta0=mdp.theta0)
    with torch.no_grad():
        for _ in range(steps):
            an = analyze(mdp.P, mdp.R, *policy.table(mdp.features))
            before = policy.theta.detach().clone()
            policy.theta.add_(alpha * an[name])
            safe.apply(policy.theta, before, an[keys[name]] if safe.active_set else None)
        return exact_reward(policy, mdp)()


def success_and_pe(final: torch.Tensor, pe: torch.Tensor, threshold: float) -> dict[str, float]:
    """Success rate (R(θ_T) > ``threshold``) with its binomial standard error √(p(1-p)/N), the
    mean plateau extent (:func:`plateau_extent`) with its standard error and the mean final
    reward of a population's final rewards ``final [N]`` and plateau extents ``pe [N]``."""
    N = final.shape[-1]
    ok = (final > threshold).double()
    p = ok.mean().item()
    return {
        "success_rate": p,
        "success_se": math.sqrt(max(p * (1 - p), 0.0) / N),
        "pe_mean": pe.mean().item(),
        "pe_se": (pe.std().item() / math.sqrt(N)) if N > 1 else 0.0,
        "final_reward_mean": final.mean().item(),
    }


def weighted_slope(
    xs: list[float], ys: list[float], ses: list[float] | None = None
) -> tuple[float, float]:
    """Least-squares slope of ys on xs and its standard error from the ys' standard errors
    (independent sizes): Var = Σ (x - x̄)² se² / (Σ (x - x̄)²)²."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if not sxx:
        return 0.0, 0.0
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
    if ses is None:
        return slope, 0.0
    var = sum((x - mx) ** 2 * e**2 for x, e in zip(xs, ses, strict=True)) / sxx**2
    return slope, math.sqrt(var)


def boxed_population(
    loss: StreamingLoss,
    policy: SigmoidPolicy,
    env: FiniteMDPEnv,
    mdp: FiniteMDP,
    alpha: float | torch.Tensor,
    box: LogitBox,
    *,
    updates: int,
    every: int,
    slice_len: int = 1,
    pre_steps: int = 0,
    oracle: ExactLSD | None = None,
    iota_rule: SplitHalfIota | None = None,
    lsd_error: bool = False,
    progress: bool = False,
    desc: str | None = None,
) -> dict[str, torch.Tensor]:
    """:func:`run_population` with ``box`` (:meth:`~torchrl_nsg.objectives.LogitBox.step_hook`,
    the active set on the loss's own ``metric()`` where it has one) after every update, the
    ``oracle``'s refresh (:class:`~torchrl_nsg.objectives.ExactLSD`, an exact LSD in place of
    the learned one) and the ``iota_rule``'s step (:class:`~torchrl_nsg.objectives.SplitHalfIota`)
    per step (the per-step runner; ``slice_len > 1`` runs the box only, in ``after_step``).

    Returns :func:`run_population`'s ``step [K]``, ``average_reward [K, N]``, ``diverged [N]``,
    ``clipped [N]`` (updates whose logits were clipped) and, per-step runner, with
    ``lsd_error`` the d-weighted relative error ``[K, N]`` of the loss's LSD critic
    (:func:`~torchrl_nsg.objectives.exact_lsd.lsd_relative_error`; row 0 after pre-learning, at
    the θ before the first update) and with an ``iota_rule`` its ι ``[K, N]`` at those steps."""
    hook, start = box.step_hook(policy.theta, getattr(loss, "metric", None))
    at = set(range(every, updates, every)) | {updates}
    probes: dict[str, list[torch.Tensor]] = {"lsd_error": [], "iota": []}

    def probe() -> None:
        if lsd_error:
            om = loss.lsd_critic.estimate()
            probes["lsd_error"].append(lsd_relative_error(om, policy, mdp))
        if iota_rule is not None:
            probes["iota"].append(iota_rule.iota.clone())

    def on_step(t: int, transition: object) -> None:
        if t == 0:  # after pre-learning, at the θ before the first update
            with torch.no_grad():
                moved = policy.theta.detach().clone()
                policy.theta.copy_(start())
                probe()
                policy.theta.copy_(moved)
        hook()
        if oracle is not None:
            oracle.refresh()
        if iota_rule is not None:
            iota_rule.on_step(t, transition)
        if t + 1 in at:
            probe()

    out = run_population(
        loss,
        policy,
        env,
        mdp,
        alpha,
        updates=updates,
        every=every,
        slice_len=slice_len,
        pre_steps=pre_steps,
        progress=progress,
        desc=desc,
        on_step=on_step if slice_len == 1 else None,
        after_step=hook,
    )
    out["clipped"] = box.clipped
    for k, v in probes.items():
        if v:
            out[k] = torch.stack(v)
    return out


def first_success(
    env: FiniteMDPEnv,
    loss: StreamingLoss,
    lr: float | torch.Tensor,
    success: Callable[[], torch.Tensor],
    *,
    steps: int,
    wall_limit_s: float | None = None,
    progress: bool = False,
    desc: str | None = None,
) -> dict:
    """Per-step training on :func:`~torchrl_nsg.training.run_online` (θ := θ + lr·direction)
    until ``success()`` ``[N]`` (bool, read after every update) has held once for every learner,
    for at most ``steps`` updates or ``wall_limit_s`` seconds (the ``on_step`` hook raises
    :class:`~torchrl_nsg.training.StopRun`).

    Returns ``first_success [N]`` (long; the 1-based step after whose update ``success`` first
    held, 0 = never), ``steps_run``, ``wall_s`` (the loop's wall time) and ``diverged [N]``."""
    first = torch.zeros_like(success(), dtype=torch.long)
    start = time.perf_counter()

    def on_step(t: int, _transition) -> None:
        first[success() & (first == 0)] = t + 1
        if bool((first > 0).all()) or (
            wall_limit_s is not None and time.perf_counter() - start > wall_limit_s
        ):
            raise StopRun

    out = run_online(
        env,
        loss,
        steps=steps,
        lr=lr,
        record={},
        final_record=False,
        on_step=on_step,
        progress=progress,
        desc=desc,
    )
    wall = time.perf_counter() - start
    return {
        "first_success": first,
        "steps_run": out["steps_run"],
        "wall_s": wall,
        "diverged": out["diverged"],
    }


def env_population(env: Any) -> tuple[FiniteMDP, torch.Tensor, tuple[float, float]]:
    """The MDP(s) of an :class:`~torchrl_nsg.config.EnvConfig` for its ``population`` learners
    (generator ``name``, ``n_states`` where the generator takes it, one draw per learner from
    ``seed``), their θ0 ``[N, n]`` (the generator's, or 0, plus ``theta0_std`` Gaussian noise)
    and the reward range (min R, max R) over the population."""
    gen = torch.Generator().manual_seed(env.seed)
    N = env.population
    kwargs: dict = {}
    if env.name in ("torus", "random_mdp"):
        kwargs.update(n_states=env.n_states, batch_shape=(N,), generator=gen)
    elif env.name == "gamma_trap_three_state":
        kwargs.update(batch_shape=(N,), generator=gen)
    mdp = make_mdp(env.name, **kwargs)
    n = mdp.n_features
    theta0 = mdp.theta0 if mdp.theta0 is not None else torch.zeros(n, dtype=torch.float64)
    theta0 = theta0.expand(N, n).clone()
    if env.theta0_std > 0:
        theta0 += env.theta0_std * torch.randn(N, n, generator=gen, dtype=theta0.dtype)
    if "reward_min" in mdp.info:
        lo, hi = float(mdp.info["reward_min"]), float(mdp.info["reward_max"])
    else:
        lo_t, hi_t = reward_range(mdp.P, mdp.R)
        lo, hi = float(lo_t.min()), float(hi_t.max())
    return mdp, theta0, (lo, hi)


def steps_to_threshold(
    normalized: torch.Tensor, steps: torch.Tensor, threshold: float
) -> torch.Tensor:
    """First recorded step of ``steps [K]`` with ``normalized [K, N] > threshold`` per learner
    ``[N]`` (NaN if never)."""
    hit = normalized > threshold  # [K, N]
    first = torch.where(hit.any(0), hit.float().argmax(0), -1)
    out = steps[first.clamp_min(0)].double()
    return torch.where(first >= 0, out, torch.nan)


def per_setting(values: Sequence[float], runs: int) -> float | torch.Tensor:
    """A hyper-parameter of a population of ``len(values)`` settings × ``runs`` learners
    (setting-major: learner ``g·runs + i`` is run i of setting g): one number when every
    setting has the same value, else the per-learner values ``[G·runs]`` (float64).

    Examples:
        >>> per_setting([0.5, 0.5], runs=3)
        0.5
        >>> per_setting([0.0, 1.0], runs=2)
        tensor([0., 0., 1., 1.], dtype=torch.float64)
    """
    if all(v == values[0] for v in values):
        return float(values[0])
    return torch.tensor(values, dtype=torch.float64).repeat_interleave(runs)


def split_settings(
    records: dict[str, Any], runs: int, shared: tuple[str, ...] = ("step", "steps_run")
) -> list[dict[str, Any]]:
    """The records of a setting-major population (:func:`per_setting`) split by setting: each
    tensor's learner dim (dim 0 of a ``[N]`` tensor, dim 1 of ``[K, N, ...]``) cut into blocks
    of ``runs``; the ``shared`` entries (the step grid) are every setting's."""
    n = next(
        v.shape[0] if v.dim() == 1 else v.shape[1] for k, v in records.items() if k not in shared
    )
    parts: list[dict[str, Any]] = []
    for g in range(n // runs):
        sl = slice(g * runs, (g + 1) * runs)
        parts.append(
            {
                k: v if k in shared else (v[sl] if v.dim() == 1 else v[:, sl])
                for k, v in records.items()
            }
        )
    return parts


def quartiles(x: torch.Tensor) -> list[list[float]]:
    """``[[q25, median, q75], ...]`` per row of ``x [K, N]`` over its finite entries (rounded
    to 4 digits; NaNs for a row without any)."""
    out = []
    for row in x:
        row = row[torch.isfinite(row)]
        if row.numel() == 0:
            out.append([math.nan] * 3)
            continue
        q = torch.quantile(row.double(), torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64))
        out.append([round(v, 4) for v in q.tolist()])
    return out


def nan_stats(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """NaN-aware mean, standard deviation (1/(n − 1)) and count of the defined values over the
    last dim of ``a [..., N]``."""
    ok = ~a.isnan()
    n = ok.sum(-1)
    mean = a.nansum(-1) / n
    var = ((a - mean.unsqueeze(-1)).nan_to_num(0.0) ** 2).sum(-1) / (n - 1).clamp_min(1)
    return mean, var.sqrt(), n
