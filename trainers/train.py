"""Main job: exact-metric policy gradients (PG, Kakade NPG, NSG) on finite MDPs.

    python trainers/train.py                       # the default experiment (about a minute)
    python trainers/train.py envs.random10.population=900 algos.nsg.lr=0.05
    python trainers/train.py env@envs.torus=torus  # add an env
    python trainers/train.py 'sweep_lrs=[0.03,0.1,0.3,1,3,10,30]'   # the step-size sweep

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
    from torchrl_nsg.experiments.metric_comparison import (
        choose_lrs,
        format_sweep,
        format_table,
        lr_sweep,
        run,
    )

    out_dir = HydraConfig.get().runtime.output_dir
    if config.sweep_lrs:
        import torch

        if config.threads:
            torch.set_num_threads(config.threads)
        rows = lr_sweep(config)
        print(format_sweep(rows, choose_lrs(rows)))
        print("\n* the chosen step size per algo (largest success, then fewest median steps)")
        return
    summary = run(config, out_dir)
    print(format_table(summary))
    print(f"\nmetrics.csv, summary.json, learning_curves.png in {out_dir}")


if __name__ == "__main__":
    main()
