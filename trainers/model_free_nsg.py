"""Model-free NSG against model-free Kakade NPG (NTD) on random MDPs (ch. 5.5 setting).

python trainers/model_free_nsg.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/model_free_nsg.py n_mdps=20 steps=2000 'n_states=[3,10]'
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.model_free_nsg import ModelFreeNSGConfig, run

main = figure_main(
    "model_free_nsg",
    ModelFreeNSGConfig,
    run,
    "model_free_nsg.png, model_free_nsg.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
