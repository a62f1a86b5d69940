"""Figure 5.1: unit-distance ellipses of F_sa, F̄_a and I on Kakade's two-state MDP.

python trainers/fig5_1.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig5_1.py n_centres=9 theta_max=8
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig5_1 import Fig51Config, run

ConfigStore.instance().store(name="base_fig5_1", node=Fig51Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig5_1")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig51Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig5_1.png, fig5_1.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
