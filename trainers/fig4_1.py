"""Figure 4.1: LSLSD(λ) estimates of the LSD on the torus (time course; relative error vs λ).

python trainers/fig4_1.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig4_1.py steps=3000 n_runs=50 'lams=[0.0,0.9]'
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig4_1 import Fig41Config, run

ConfigStore.instance().store(name="base_fig4_1", node=Fig41Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig4_1")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig41Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig4_1.png, fig4_1.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
