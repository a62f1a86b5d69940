# Figures 3.4/3.5 (ch. 3.2.5, Table 3.3): NTD vs NAC on Kakade's two-state MDP with redundant
# random normalized features, n in {2, 5, 15, 50, 100}, 100 runs each, success within 50 000 steps.
defaults:
  - base_fig3_4
  - _self_

# NAC solves in the 4-dim span of its joint features (the same estimate as the full 2n x 2n
# SVD solve, ~100x cheaper per step at n = 100 in our runs; see
# torchrl_nsg/experiments/fig3_4.py). The full solve's per-step cost is still timed over
# nac_full_timing_steps steps per n and is the NAC cost that fig 3.5's wall-time ratio reports.
# nac_basis=false runs the full solve throughout.
nac_basis: true
nac_full_timing_steps: 300

hydra:
  job:
    name: fig3_4  # the log file is named after the figure, not the shared entry module
