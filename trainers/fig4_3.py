"""Figure 4.3: angle of PG estimates to the exact ∇R on the fig 4.2 MDP (LSLSD-PG, GPOMDP, AC).

python trainers/fig4_3.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig4_3.py n_runs=500 steps=1000 gamma=0.99
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig4_3 import Fig43Config, run

ConfigStore.instance().store(name="base_fig4_3", node=Fig43Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig4_3")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig43Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig4_3.png, fig4_3.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
