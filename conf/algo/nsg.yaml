# Natural stationary policy gradient, G = F_sa (eq 5.4).
# alpha = 10: the step-size sweep's choice (torchrl_nsg/experiments/metric_comparison.py).
defaults:
  - base_algo
metric: nsg
lr: 10.0
step_rule: fixed
