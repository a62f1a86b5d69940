# Kakade's two-state MDP (fig 3.2/3.3), theta0 = [1.4, -2.2]; R in [0, 2].
defaults:
  - base_env
name: kakade_two_state
population: 1
steps: 1000
