"""Figure 3.3: NTD at β ∈ {0, .99, .995, .999, .9995, 1} and Kimura's AC, two-state MDP.

python trainers/fig3_3.py                      # thesis scale (10 runs x 1e6 steps per setting)
python trainers/fig3_3.py steps=30000 'lams=[]' 'ac_alpha_theta=[]'    # reduced, NTD only
"""

from __future__ import annotations

import json
import sys

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_nsg.config import to_dataclass
from torchrl_nsg.experiments.fig3_3 import Fig33Config, run

ConfigStore.instance().store(name="base_fig3_3", node=Fig33Config)


@hydra.main(version_base=None, config_path="../conf", config_name="fig3_3")
def main(cfg: DictConfig) -> None:
    try:
        config = to_dataclass(cfg, Fig33Config)
    except ValueError as err:
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    out_dir = HydraConfig.get().runtime.output_dir
    summary = run(config, out_dir)
    print(json.dumps(summary, indent=2))
    print(f"\nfig3_3.png, fig3_3.csv, summary.json in {out_dir}")


if __name__ == "__main__":
    main()
