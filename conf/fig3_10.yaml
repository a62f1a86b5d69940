# Figure 3.10 (ch. 3.3.3): extended NTD vs NTD on the three-state MDP with an inadequate policy.
defaults:
  - base_fig3_10
  - _self_

hydra:
  job:
    name: fig3_10  # the log file is named after the figure, not the shared entry module
