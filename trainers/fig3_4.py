"""Figures 3.4/3.5: NTD against NAC on Kakade's two-state MDP with redundant features.

python trainers/fig3_4.py                                  # thesis scale (Table 3.3, 100 runs)
python trainers/fig3_4.py dims=[2,5] n_runs=20 max_steps=20000
python trainers/fig3_4.py wall_limit_s=60                  # cap each population's wall time
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig3_4 import Fig34Config, run

ConfigStore.instance().store(name="base_fig3_4", node=Fig34Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig3_4")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig34Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig3_4.png, fig3_4.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
