# Figures 5.3-5.5 (ch. 5.5): exact-metric learners (NSG, Kakade, PG, pseudo-Newton) on random
# MDPs, |S| in {3, ..., 40}, 900 MDPs each, under two protocols shown side by side:
#   thesis (default): eq 5.2 with a fixed alpha per metric, no line search, only the logit bound,
#     T = 2000; alpha per metric from the sweep (sweep_*) on MDPs disjoint from the study's
#     (thesis_lrs.<metric>=... overrides it);
#   safeguarded: one metric length ||dtheta||_G = 0.3 for all metrics, monotone line search, T = 300.
# saturation: project (a step is projected at the logit bound) | clip (zero derivative beyond it);
# compare lists the further variants ("protocol" or "protocol/saturation").
defaults:
  - base_fig5_3
  - _self_

protocol: thesis
saturation: project
compare: [safeguarded, thesis/clip]

hydra:
  job:
    name: fig5_3  # the log file is named after the figure, not the shared entry module
