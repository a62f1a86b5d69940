"""Figures 4.4/4.5: policy optimization on the fig 4.2 MDP over a learning-rate sweep (ch. 4.4.2).

python trainers/fig4_4.py                      # PNGs + CSV + JSON in Hydra's run directory
python trainers/fig4_4.py n_runs=200 steps=500 'alphas=[0.02,0.08]'
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig4_4 import Fig44Config, run

main = figure_main(
    "fig4_4",
    Fig44Config,
    run,
    "fig4_4.png, fig4_5.png, fig4_4.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
