"""Figure 3.3: NTD at β ∈ {0, .99, .995, .999, .9995, 1} and Kimura's AC, two-state MDP.

python trainers/fig3_3.py                      # thesis scale (10 runs x 1e6 steps per setting)
python trainers/fig3_3.py steps=30000 'lams=[]' 'ac_alpha_theta=[]'    # reduced, NTD only
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig3_3 import Fig33Config, run

main = figure_main(
    "fig3_3",
    Fig33Config,
    run,
    "fig3_3.png, fig3_3.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
