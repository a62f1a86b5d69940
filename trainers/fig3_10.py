"""Figure 3.10: θ phase planes of extended NTD and NTD on the three-state MDP (tables 3.5/3.6).

python trainers/fig3_10.py                      # PNG + CSV + JSON in Hydra's run directory
python trainers/fig3_10.py steps=5000 n_runs=20
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig3_10 import Fig310Config, run

main = figure_main(
    "fig3_10",
    Fig310Config,
    run,
    "fig3_10.png, fig3_10.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
