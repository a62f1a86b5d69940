"""Env steps per second of a population of pendulums (PendulumSwingUpEnv, thesis §3.2.5).

A population of N pendulums is one batched environment, so the cost of a step should hardly grow
with N (DESIGN.md, *Populations*). Torques are drawn from a fixed random table (no policy), so
the numbers are the environment's own cost. Loops measured:

* ``step_and_maybe_reset`` — ``env.step_and_maybe_reset(td)`` (step + step_mdp + auto-reset at the
  20 s episode end: the collector's loop);
* ``step+step_mdp`` — ``env.step(td)`` and ``torchrl.envs.utils.step_mdp`` (no reset; the episode
  length is raised so that no pendulum reaches its end);
* ``_step`` — the env's private ``_step`` only (no EnvBase bookkeeping): a lower bound on the cost
  of the dynamics (RK4 with ``substeps`` substeps), not a supported loop.

Sizes and loops are interleaved in every repeat and the median over repeats is reported, with the
pendulum-steps/s of each N relative to N = 1 ("speed-up").

Usage: ``python bench/bench_pendulum.py --steps 2000 --sizes 1 30 1000 --threads 1``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from torchrl_nsg.envs.pendulum import PendulumSwingUpEnv


def make(n: int, substeps: int, episode_seconds: float, seed: int = 0) -> PendulumSwingUpEnv:
    return PendulumSwingUpEnv(
        batch_size=(n,), substeps=substeps, episode_seconds=episode_seconds, seed=seed
    )


def torque_table(n: int, seed: int = 0) -> torch.Tensor:
    """64 random torque vectors ``[64, n, 1]`` (about a third beyond ±u_max), reused in turn."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn((64, n, 1), generator=g, dtype=torch.float64) * 4.0


def loop_step_and_maybe_reset(env, torques, steps: int) -> None:
    td = env.reset()
    for t in range(steps):
        td["action"] = torques[t % 64]
        _, td = env.step_and_maybe_reset(td)


def loop_step_mdp(env, torques, steps: int) -> None:
    td = env.reset()
    for t in range(steps):
        td["action"] = torques[t % 64]
        td = step_mdp(env.step(td))


def loop_private_step(env, torques, steps: int) -> None:
    env.reset()
    td = TensorDict({}, batch_size=env.batch_size)
    for t in range(steps):
        td.set("action", torques[t % 64])
        env._step(td)


LOOPS: dict[str, Callable] = {
    "step_and_maybe_reset": loop_step_and_maybe_reset,
    "step+step_mdp": loop_step_mdp,
    "_step": loop_private_step,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1000, help="env steps per timing")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 30, 1000])
    parser.add_argument("--substeps", type=int, default=5, help="RK4 substeps per control step")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (median)")
    parser.add_argument("--loops", nargs="+", default=list(LOOPS), choices=list(LOOPS))
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    # the reset loop keeps the 20 s episodes; the others never reach an episode end
    long = 0.02 * (args.steps + 100)
    setups = {
        (k, n): (
            make(n, args.substeps, 20.0 if k == "step_and_maybe_reset" else max(20.0, long)),
            torque_table(n),
        )
        for k in args.loops
        for n in args.sizes
    }
    times: dict[tuple[str, int], list[float]] = {key: [] for key in setups}
    with torch.no_grad():
        for (k, _), (env, torques) in setups.items():  # warm-up
            LOOPS[k](env, torques, 20)
        for _ in range(args.repeats):
            for n in args.sizes:
                for k in args.loops:
                    env, torques = setups[(k, n)]
                    t0 = time.perf_counter()
                    LOOPS[k](env, torques, args.steps)
                    times[(k, n)].append(time.perf_counter() - t0)

    print(
        f"PendulumSwingUpEnv float64, substeps={args.substeps}, steps={args.steps}, "
        f"threads={torch.get_num_threads()}, median of {args.repeats} interleaved repeats"
    )
    header = f"{'loop':<22}{'N':>6}{'steps/s':>12}{'pendulum-steps/s':>18}{'speed-up':>10}"
    print(header)
    print("-" * len(header))
    for k in args.loops:
        base = None
        for n in args.sizes:
            t = statistics.median(times[(k, n)])
            sps = args.steps / t
            psps = n * sps
            base = psps if base is None else base
            print(f"{k:<22}{n:>6}{sps:>12.0f}{psps:>18.0f}{psps / base:>9.1f}x")
        print()


if __name__ == "__main__":
    main()
