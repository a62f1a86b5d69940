defaults:
  - base_env
name: torus
n_states: 7
population: 100
steps: 1000
