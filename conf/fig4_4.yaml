# Figures 4.4/4.5 (ch. 4.4.2): LSLSD-PG:b, LSLSD-PG:b*, GPOMDP:V and Actor-Critic:V optimizing θ
# on the fig 4.2 MDP, 1000 runs per learning rate, β = .99, 50 pre-learning steps with α = 0.
defaults:
  - base_fig4_4
  - _self_

hydra:
  job:
    name: fig4_4  # the log file is named after the figure, not the shared entry module
