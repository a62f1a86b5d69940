"""Figures 4.4/4.5: policy optimization on the fig 4.2 MDP over a learning-rate sweep (ch. 4.4.2).

python trainers/fig4_4.py                      # PNGs + CSV + JSON in Hydra's run directory
python trainers/fig4_4.py n_runs=200 steps=500 'alphas=[0.02,0.08]'
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig4_4 import Fig44Config, run

ConfigStore.instance().store(name="base_fig4_4", node=Fig44Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig4_4")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig44Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig4_4.png, fig4_5.png, fig4_4.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
