# Figure 5.1 (ch. 5.4): metric ellipses on Kakade's two-state MDP with one-hot features.
defaults:
  - base_fig5_1
  - _self_

hydra:
  job:
    name: fig5_1  # the log file is named after the figure, not the shared entry module
