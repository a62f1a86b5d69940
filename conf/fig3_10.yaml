# Figure 3.10 (ch. 3.3.3): extended NTD vs NTD on the three-state MDP with an inadequate policy.
defaults:
  - base_fig3_10
  - _self_
