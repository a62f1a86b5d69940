# Pseudo-Newton, G = -H~ (ch. 5.5.1 (iv); spectral absolute value of -H with a relative floor).
defaults:
  - base_algo
metric: newton
lr: 0.1
step_rule: fixed
