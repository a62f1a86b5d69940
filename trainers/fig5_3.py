"""Figures 5.3–5.5: the random-MDP study of ch. 5.5 (success rate and plateau extent per |S|).

python trainers/fig5_3.py                     # thesis scale: 8 sizes × 900 MDPs, both protocols
python trainers/fig5_3.py n_mdps=100 compare=[] protocol=safeguarded
python trainers/fig5_3.py run_sweep=false thesis_lrs.nsg=3 thesis_lrs.kakade=3 \
    thesis_lrs.identity=100 thesis_lrs.newton=1
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.fig5_3 import Fig53Config, run

main = figure_main(
    "fig5_3",
    Fig53Config,
    run,
    "fig5_3.png, fig5_4.png, fig5_5.png, fig5_4_5.csv, fig5_3.csv, sweep.csv, summary.json",
    Path(__file__).parents[1] / "conf",
)

if __name__ == "__main__":
    main()
