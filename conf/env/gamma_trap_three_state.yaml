defaults:
  - base_env
name: gamma_trap_three_state
population: 100
steps: 1000
