# Figure 4.3 (ch. 4.4.2): mean/std over 2500 runs of the angle between PG estimates and the exact
# ∇R on the fig 4.2 MDP, policy fixed, β = 1. gamma: discount of GPOMDP:V and Actor-Critic:V
# (not printed in the thesis; they estimate the biased gradient ∇^γR).
defaults:
  - base_fig4_3
  - _self_

hydra:
  job:
    name: fig4_3  # the log file is named after the figure, not the shared entry module
