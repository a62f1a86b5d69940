"""Main job: exact-metric policy gradients (PG, Kakade NPG, NSG) on finite MDPs.

    python trainers/train.py                       # the default experiment (about a minute)
    python trainers/train.py envs.random10.population=900 algos.nsg.lr=0.05
    python trainers/train.py env@envs.torus=torus  # add an env

Every algo in ``algos`` runs on every env in ``envs``; outputs go to Hydra's run directory.
"""

from __future__ import annotations

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import register_configs, to_config

register_configs()


@hydra.main(version_base=None, config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    try:
        config = to_config(cfg)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    from torchrl_nsg.experiments.exact_metrics import format_table, run

    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(format_table(summary))
    print(f"\nmetrics.csv, summary.json, learning_curves.png in {out_dir}")


if __name__ == "__main__":
    main()
