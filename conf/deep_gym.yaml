# Deep-policy benchmark, reduced default: CartPole only, every algorithm, 2 seeds, 8192 frames
# per run, no lr sweep (each algorithm runs with its configured lr; sweep.enabled=true adds one
# on seed 100). Measured on a shared 2-core machine: 8.5 min wall, 216 s CPU (23-33 s per run).
# The full benchmark is conf/deep_gym/full.yaml.
defaults:
  - base_deep_gym
  - deep_gym/env@envs.cartpole: cartpole
  - deep_gym/algo@algos.a2c: a2c
  - deep_gym/algo@algos.ppo: ppo
  - deep_gym/algo@algos.ntd: ntd
  - deep_gym/algo@algos.extended_ntd: extended_ntd
  - deep_gym/algo@algos.lslsd_pg: lslsd_pg
  - deep_gym/algo@algos.nsg: nsg
  - _self_

envs:
  cartpole:
    frames: 8192
    seeds: [0, 1]
sweep:
  enabled: false
  seeds: [100]
  frames_fraction: 1.0
logger:
  backend: csv
window: 10
n_points: 40
threads: 1

hydra:
  job:
    name: deep_gym
