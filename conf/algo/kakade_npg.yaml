# Kakade's natural policy gradient, G = F_a (eq 5.7).
defaults:
  - base_algo
metric: kakade
lr: 0.1
step_rule: fixed
