# @package _global_
# The full deep-policy benchmark (hours on a 2-core machine; run it where there are cores):
#   python trainers/deep_gym.py --config-name deep_gym/full
# CartPole 100k frames x 5 seeds, Acrobot 150k x 3, Pendulum 200k x 3, every algorithm, each
# with its lr_sweep tried first on seeds 100 and 101 (not table seeds) over half the env's
# budget.
defaults:
  - /base_deep_gym
  - env@envs.cartpole: cartpole
  - env@envs.acrobot: acrobot
  - env@envs.pendulum: pendulum
  - algo@algos.a2c: a2c
  - algo@algos.ppo: ppo
  - algo@algos.ntd: ntd
  - algo@algos.extended_ntd: extended_ntd
  - algo@algos.lslsd_pg: lslsd_pg
  - algo@algos.nsg: nsg
  - _self_

sweep:
  enabled: true
  seeds: [100, 101]
  frames_fraction: 0.5
logger:
  backend: csv
window: 10
n_points: 50
threads: 1

hydra:
  job:
    name: deep_gym_full
