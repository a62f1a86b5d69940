defaults:
  - base_env
name: three_state
population: 1
steps: 1000
