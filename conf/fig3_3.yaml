# Figure 3.3 (ch. 3.2.5): NTD at several forgetting rates beta vs Kimura's actor-critic on
# Kakade's two-state MDP; meta-parameters of Table 3.2, 10 runs per setting.
defaults:
  - base_fig3_3
  - _self_

hydra:
  job:
    name: fig3_3  # the log file is named after the figure, not the shared entry module
