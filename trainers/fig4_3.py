"""Figure 4.3: angle of PG estimates to the exact ∇R on the fig 4.2 MDP (LSLSD-PG, GPOMDP, AC).

python trainers/fig4_3.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig4_3.py n_runs=500 steps=1000 gamma=0.99
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig4_3 import Fig43Config, run

main = figure_main(
    "fig4_3",
    Fig43Config,
    run,
    "fig4_3.png, fig4_3.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
