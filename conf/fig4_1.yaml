# Figure 4.1 (ch. 4.4.1): LSLSD(λ) on the stochastic torus. A: one 3-state run, LSLSD(0) against
# the exact LSD; B/C: relative error to Proposition 7's Ω*, 200 runs of 7-state tori, proper (7)
# and deficient (6) features. λ = 1 is outside LSLSD(λ)'s range [0, 1): .99 stands in for it.
defaults:
  - base_fig4_1
  - _self_

hydra:
  job:
    name: fig4_1  # the log file is named after the figure, not the shared entry module
