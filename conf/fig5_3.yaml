# Figures 5.3-5.5 (ch. 5.5): exact-metric learners (NSG, Kakade, PG, pseudo-Newton) on random
# MDPs, |S| in {3, ..., 40}, 900 MDPs each; one step rule for all metrics (||dtheta||_G = lr),
# lr and the horizon chosen by the sensitivity sweep (sweep_*), which this job also runs.
defaults:
  - base_fig5_3
  - _self_

hydra:
  job:
    name: fig5_3  # the log file is named after the figure, not the shared entry module
