"""Deep-policy benchmark: NTD, extended NTD, LSLSD-PG:b* and model-free NSG on MLP actors against
TorchRL's A2C and PPO on gymnasium tasks (see conf/deep_gym.yaml,
torchrl_nsg/experiments/deep_gym.py and, for one learner, torchrl_nsg/gym_learners.py).

python trainers/deep_gym.py                          # reduced: CartPole, all algorithms, 2 seeds
python trainers/deep_gym.py --config-name deep_gym/full   # CartPole 100k x 5, Acrobot 150k x 3,
                                                     # Pendulum 200k x 3, with the lr sweep
python trainers/deep_gym.py envs.cartpole.frames=20480 sweep.enabled=true logger.backend=none
python trainers/deep_gym.py --config-name deep_gym/full -m hydra/launcher=local \
    cache_dir=/tmp/deep_gym_runs only_algos=[a2c,ppo],[ntd,extended_ntd],[lslsd_pg,nsg]
                                                     # 3 jobs sharing one run cache; then the
                                                     # same command without -m and only_algos
                                                     # assembles the whole table
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.deep_gym import DeepGymConfig, format_table, run
from torchrl_nsg.experiments.entry import figure_main


def _run(cfg: DeepGymConfig, out_dir: str) -> dict:
    summary = run(cfg, out_dir)
    print(format_table(summary))
    return summary


main = figure_main(
    "deep_gym",
    DeepGymConfig,
    _run,
    "deep_gym.png, deep_gym.csv, deep_gym_runs.csv, summary.json, logs/",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
