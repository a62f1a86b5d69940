# Kakade's natural policy gradient, G = F_a (eq 5.7).
# alpha = 3: the step-size sweep's choice (torchrl_nsg/experiments/metric_comparison.py).
defaults:
  - base_algo
metric: kakade
lr: 3.0
step_rule: fixed
