"""Figure 3.10: θ phase planes of extended NTD and NTD on the three-state MDP (tables 3.5/3.6).

python trainers/fig3_10.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig3_10.py steps=5000 n_runs=20
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig3_10 import Fig310Config, run

ConfigStore.instance().store(name="base_fig3_10", node=Fig310Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig3_10")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig310Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig3_10.png, fig3_10.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
