"""Frames per second of every deep-gym algorithm, one env against ``num_envs`` envs side by side.

Each algorithm of ``torchrl_nsg.gym_learners`` (its ``conf/deep_gym/algo/<name>.yaml``
settings, the CartPole task of ``conf/deep_gym/env/cartpole.yaml``) trains ``--frames`` frames
from seed 0 once with one env and once with ``--num-envs`` envs (gymnasium's ``SyncVectorEnv``,
the same ``frames_per_batch`` in total, so the same number of actor updates per frame), in turn,
``--repeats`` times; reported: the median frames per second of wall time and of this process's
CPU time (on a shared machine the CPU rate moves much less with the load than the wall rate) and
their ratio N envs / 1 env. The γ-free learners run one env (``num_envs`` is refused for them):
their one-env rate is reported alone.

Run::

    OMP_NUM_THREADS=1 python bench/bench_deep_gym.py --frames 4096 --num-envs 8
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch
from omegaconf import OmegaConf

from torchrl_nsg.gym_learners import ALGORITHMS, DeepAlgoConfig, GymTaskConfig, train_one

CONF = Path(__file__).parents[1] / "conf" / "deep_gym"


def _config(algo: str, num_envs: int) -> DeepAlgoConfig:
    base = OmegaConf.to_container(OmegaConf.load(CONF / "algo" / f"{algo}.yaml"))
    base.pop("lr_sweep", None)
    base["num_envs"] = num_envs
    return DeepAlgoConfig(**base)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=4096)
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--algos", nargs="*", default=sorted(ALGORITHMS))
    args = ap.parse_args()
    torch.set_num_threads(1)
    task = GymTaskConfig(**OmegaConf.to_container(OmegaConf.load(CONF / "env" / "cartpole.yaml")))
    print(f"CartPole-v1, {args.frames} frames per run, seed 0, {args.repeats} repeat(s)")
    print(f"{'algorithm':<14}{'envs':>5}{'frames/s wall':>15}{'frames/s CPU':>14}{'CPU ratio':>11}")
    for algo in args.algos:
        counts = [1, args.num_envs]
        rates: dict[int, list[tuple[float, float]]] = {n: [] for n in counts}
        for _ in range(args.repeats):
            for n in counts:
                acfg = _config(algo, n)
                res = train_one(task, acfg, 0, acfg.lr, frames=args.frames)
                rates[n].append((res.frames / res.wall_s, res.frames / res.cpu_s))
        base_cpu = statistics.median(c for _, c in rates[1])
        for n in counts:
            wall = statistics.median(w for w, _ in rates[n])
            cpu = statistics.median(c for _, c in rates[n])
            print(f"{algo:<14}{n:>5}{wall:>15.0f}{cpu:>14.0f}{cpu / base_cpu:>10.2f}x")


if __name__ == "__main__":
    main()
