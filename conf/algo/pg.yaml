# Ordinary policy gradient, G = I. A fixed step alpha shows Kakade's plateau.
defaults:
  - base_algo
metric: identity
lr: 1.0
step_rule: fixed
