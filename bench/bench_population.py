"""Learner-steps per second of a population of sigmoid learners on FiniteMDPEnv.

Each of the N learners has its own 20-state random MDP (thesis ch. 5.5.1, ``random_mdp``) and its
own θ; one learner-step is: sample a ~ π(·|s) (policy forward), env step, and the score
ψ = ∇θ ln π(a|s) (``policy.score``). The population is a leading batch dim, so the cost of a step
should grow much more slowly than N (docs/design.md#population-convention).

Loops measured (all TorchRL-conventional, same work per step):

* ``step_and_maybe_reset`` — ``policy(td)``, ``env.step_and_maybe_reset(td)`` (step + step_mdp +
  done check: the collector's loop);
* ``step+step_mdp`` — ``policy(td)``, ``env.step(td)``, ``torchrl.envs.utils.step_mdp``;
* ``rollout`` — ``env.rollout(chunk, policy)`` in chunks (``auto_reset=False``), scores computed
  on the whole ``[N, chunk]`` slice afterwards;
* ``_step`` — the env's private ``_step`` and a hand-written key move (no EnvBase bookkeeping):
  a lower bound on the per-step overhead, not a supported loop.

Sizes and loops are interleaved in every repeat and the median over repeats is reported.

Usage: ``python bench/bench_population.py --steps 2000 --sizes 1 10 100 1000 --threads 2``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from torchrl_nsg.envs import FiniteMDPEnv, random_mdp
from torchrl_nsg.modules import SigmoidPolicy

N_STATES = 20


def make(n: int, seed: int = 0) -> tuple[FiniteMDPEnv, SigmoidPolicy]:
    """N learners, each with its own random MDP ``[N, S, 2, S]`` and θ ``[N, S]``.

    Rewards are left unnormalized (``normalize=False``): normalization needs the exact reward
    range of every MDP and does not change the cost of a step.
    """
    gen = torch.Generator().manual_seed(seed)
    mdp = random_mdp(N_STATES, batch_shape=(n,), generator=gen, normalize=False)
    env = FiniteMDPEnv.from_mdp(mdp, seed=seed)
    policy = SigmoidPolicy(N_STATES, population_shape=(n,), theta0=mdp.theta0)
    return env, policy


def loop_step_and_maybe_reset(env, policy, steps: int) -> None:
    td = env.reset()
    for _ in range(steps):
        td = policy(td)
        policy.score(td["observation"], td["action"])
        _, td = env.step_and_maybe_reset(td)


def loop_step_mdp(env, policy, steps: int) -> None:
    td = env.reset()
    for _ in range(steps):
        td = policy(td)
        policy.score(td["observation"], td["action"])
        td = step_mdp(env.step(td))


def loop_rollout(env, policy, steps: int, chunk: int = 100) -> None:
    td = env.reset()
    done = 0
    while done < steps:
        t = min(chunk, steps - done)
        out = env.rollout(t, policy, auto_reset=False, tensordict=td)
        policy.score(out["observation"], out["action"])  # [N, t, n]
        td = step_mdp(out[..., -1])
        done += t


def loop_private_step(env, policy, steps: int) -> None:
    td = env.reset()
    for _ in range(steps):
        td = policy(td)
        policy.score(td["observation"], td["action"])
        nxt = env._step(td)
        td = TensorDict(
            {"observation": nxt["observation"], "state": nxt["state"]},
            batch_size=env.batch_size,
        )


LOOPS: dict[str, Callable] = {
    "step_and_maybe_reset": loop_step_and_maybe_reset,
    "step+step_mdp": loop_step_mdp,
    "rollout": loop_rollout,
    "_step": loop_private_step,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1000, help="env steps per timing")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100, 1000])
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (median)")
    parser.add_argument("--loops", nargs="+", default=list(LOOPS), choices=list(LOOPS))
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    setups = {n: make(n) for n in args.sizes}
    times: dict[tuple[str, int], list[float]] = {(k, n): [] for k in args.loops for n in args.sizes}
    with torch.no_grad():
        for env, policy in setups.values():  # warm-up
            for k in args.loops:
                LOOPS[k](env, policy, 20)
        for _ in range(args.repeats):
            for n in args.sizes:
                env, policy = setups[n]
                for k in args.loops:
                    t0 = time.perf_counter()
                    LOOPS[k](env, policy, args.steps)
                    times[(k, n)].append(time.perf_counter() - t0)

    print(
        f"FiniteMDPEnv + SigmoidPolicy, random_mdp S={N_STATES}, steps={args.steps}, "
        f"threads={torch.get_num_threads()}, median of {args.repeats} interleaved repeats"
    )
    header = f"{'loop':<22}{'N':>6}{'steps/s':>12}{'learner-steps/s':>18}{'speed-up':>10}"
    print(header)
    print("-" * len(header))
    for k in args.loops:
        base = None
        for n in args.sizes:
            t = statistics.median(times[(k, n)])
            sps = args.steps / t
            lsps = n * sps
            base = lsps if base is None else base
            print(f"{k:<22}{n:>6}{sps:>12.0f}{lsps:>18.0f}{lsps / base:>9.1f}x")
        print()


if __name__ == "__main__":
    main()
