"""Populations of learners on finite MDPs: sampled chains, per-step and slice runs with the
exact R(θ) of every learner recorded, and the grids and curve statistics of the figures.

A population is a leading batch dim ``[N]`` (or ``[*pop]``) of every policy, loss, env and MDP
tensor (docs/design.md, *Population convention*); each learner may have its own MDP
(``P, R [N, S, A, S]``). The runners are :func:`~torchrl_nsg.training.run_online` (per step)
and :func:`~torchrl_nsg.training.train_online` (the TorchRL face on env slices).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from torchrl_nsg.envs import FiniteMDP, FiniteMDPEnv
from torchrl_nsg.exact import average_reward, policy_chain, stationary_distribution
from torchrl_nsg.modules import FinitePolicy
from torchrl_nsg.objectives import RecordingLoss
from torchrl_nsg.objectives.common import StreamingLoss
from torchrl_nsg.training import ContinuingChains, run_online, train_online

__all__ = [
    "checkpoints",
    "env_slices",
    "exact_reward",
    "first_crossing",
    "plateau_extent",
    "record_grid",
    "run_population",
    "simulate_chains",
    "train_population",
    "transitions",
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


def checkpoints(steps: int, n: int) -> list[int]:
    """Up to ``n`` distinct, roughly log-spaced step counts in ``[1, steps]``, ending at
    ``steps``."""
    if n == 1:
        return [steps]
    pts = {max(1, round(math.exp(math.log(steps) * k / (n - 1)))) for k in range(n)}
    return sorted(pts | {steps})
