"""Figure 5.1: unit-distance ellipses of F_sa, F̄_a and I on Kakade's two-state MDP.

python trainers/fig5_1.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig5_1.py n_centres=9 theta_max=8
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig5_1 import Fig51Config, run

main = figure_main(
    "fig5_1",
    Fig51Config,
    run,
    "fig5_1.png, fig5_1.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
