# Figures 3.4/3.5 (ch. 3.2.5, Table 3.3): NTD vs NAC on Kakade's two-state MDP with redundant
# random normalized features, n in {2, 5, 15, 50, 100}, 100 runs each, success within 50 000 steps.
defaults:
  - base_fig3_4
  - _self_

hydra:
  job:
    name: fig3_4  # the log file is named after the figure, not the shared entry module
