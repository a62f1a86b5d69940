# Ordinary policy gradient, G = I. A fixed step alpha shows Kakade's plateau.
# alpha = 10: the step-size sweep's choice (torchrl_nsg/experiments/metric_comparison.py).
defaults:
  - base_algo
metric: identity
lr: 10.0
step_rule: fixed
