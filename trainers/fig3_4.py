"""Figures 3.4/3.5: NTD against NAC on Kakade's two-state MDP with redundant features.

python trainers/fig3_4.py                                  # thesis scale (Table 3.3, 100 runs)
python trainers/fig3_4.py dims=[2,5] n_runs=20 max_steps=20000
python trainers/fig3_4.py wall_limit_s=60                  # cap each population's wall time
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig3_4 import Fig34Config, run

main = figure_main(
    "fig3_4",
    Fig34Config,
    run,
    "fig3_4.png, fig3_4.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
