"""Pendulum swing-up: Figure 3.7 (see conf/fig3_7.yaml and torchrl_nsg/experiments/swing_up.py).

python trainers/fig3_7.py                 # the configured scale (30 runs per setting)
python trainers/fig3_7.py episodes=150 runs=10    # reduced
python trainers/fig3_7.py --config-name fig3_7_readings   # NTD and AC under both readings of
                                          # the reward's velocity scale (50π, 5π), 1000 episodes
"""

from __future__ import annotations

from pathlib import Path

from torchrl_nsg.experiments.entry import figure_main
from torchrl_nsg.experiments.swing_up import PendulumConfig, run

main = figure_main(
    "fig3_7",
    PendulumConfig,
    run,
    "fig3_7.png, fig3_7.csv, summary.json",
    Path(__file__).parents[1] / "conf",
    schema_name="pendulum",
)

if __name__ == "__main__":
    main()
