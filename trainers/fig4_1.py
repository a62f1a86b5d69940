"""Figure 4.1: LSLSD(λ) estimates of the LSD on the torus (time course; relative error vs λ).

python trainers/fig4_1.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig4_1.py steps=3000 n_runs=50 'lams=[0.0,0.9]'
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig4_1 import Fig41Config, run

main = figure_main(
    "fig4_1",
    Fig41Config,
    run,
    "fig4_1.png, fig4_1.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
