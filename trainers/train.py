"""Main job: exact-metric policy gradients (PG, Kakade NPG, NSG) on finite MDPs.

    python trainers/train.py                       # the default experiment (about a minute)
    python trainers/train.py envs.random10.population=900 algos.nsg.lr=0.05
    python trainers/train.py +env@envs.torus=torus  # add an env
    python trainers/train.py 'sweep_lrs=[0.03,0.1,0.3,1,3,10,30]'   # the step-size sweep

Every algo in ``algos`` runs on every env in ``envs``; outputs go to Hydra's run directory,
which this run claims first (writable, not held by another running job, not holding another
config's outputs). Each (env, algo) pair checkpoints there (``checkpoint_every``), so rerunning
the same command after a kill resumes; the CSV, JSON and PNG are written atomically at the end.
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
    from torchrl_nsg.experiments.entry import claim_run_dir
    from torchrl_nsg.experiments.metric_comparison import (
        choose_lrs,
        format_sweep,
        format_table,
        run,
        write_sweep,
    )

    out_dir = HydraConfig.get().runtime.output_dir
    try:
        lock = claim_run_dir(out_dir, "train", config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    try:
        if config.sweep_lrs:
            rows = write_sweep(config, out_dir)
            print(format_sweep(rows, choose_lrs(rows)))
            print("\n* the chosen step size per algo (largest success, then fewest median steps)")
            print(f"sweep.csv in {out_dir}")
            return
        summary = run(config, out_dir)
    finally:
        lock.release()
    print(format_table(summary))
    written = "metrics.csv, summary.json" + (", learning_curves.png" if config.plot else "")
    print(f"\n{written} in {out_dir}")


if __name__ == "__main__":
    main()
