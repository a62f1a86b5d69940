# Natural stationary policy gradient, G = F_sa (eq 5.4).
defaults:
  - base_algo
metric: nsg
lr: 0.1
step_rule: fixed
