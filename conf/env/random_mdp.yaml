# Random MDPs of ch. 5.5.1 (R normalized to [0, 1]); one MDP, features and theta0 per learner.
defaults:
  - base_env
name: random_mdp
n_states: 10
population: 100
steps: 1000
