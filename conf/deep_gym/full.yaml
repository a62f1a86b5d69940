# @package _global_
# The full deep-policy benchmark:
#   python trainers/deep_gym.py --config-name deep_gym/full
# CartPole 100k frames, Acrobot 150k, Pendulum 200k, 3 seeds each, every algorithm on 8
# vectorised envs (one Collector batch = 8 envs x frames_per_batch / 8 steps), each with its
# lr_sweep tried first on seed 100 (not a table seed) over a quarter of the env's budget.
# Resumable: every finished run is kept in runs/ of the run directory (cache_dir); rerun the
# same command with the same hydra.run.dir to go on.
#
# 8 envs of one streaming learner: each step averages the increments of the 8 chains, so every
# LMS recursion (NTD's w, the TD critic's v, extended NTD's B, NSG's w) takes one step per 8
# frames. Its step size is 8 times the one-env default, so that it moves as far per frame
# (CartPole, seed 100, 40k frames, NTD: final return 207 with the one-env alpha_w, alpha_v and
# 326 with 8 times them). The forgetting factors of the gamma-free pair are raised to the 8th
# power for the same reason: the statistics then span as many actor updates as with one env.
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

envs:
  cartpole:
    seeds: [0, 1, 2]
# The lr grids of ppo and lslsd_pg are extended: on CartPole their sweeps chose the grid's end
# (ppo 0.003 of [0.00025, 0.001, 0.003], then the middle of the grid with 0.01; lslsd_pg 0.0003
# of [0.0003, 0.001, 0.003], then 0.0001 of the grid with 0.0001, so 0.00003 was added too; ntd
# 0.001 of [0.001, 0.003, 0.01], so both NTD grids start at 0.0003; extended_ntd then 0.01 of
# [0.0003, 0.001, 0.003, 0.01], so its grid ends at 0.03; nsg 1.0 of [0.1, 0.3, 1.0], so its
# grid ends at 3.0; on Acrobot ntd chose 0.01, so its grid ends at 0.03, and extended_ntd 0.03,
# so its grid ends at 0.1; on Pendulum a2c, ntd and extended_ntd chose 0.0003, lslsd_pg 0.00003
# and nsg 0.1, the low ends, so their grids start one step lower).
algos:
  a2c:
    num_envs: 8
    lr_sweep: [0.0001, 0.0003, 0.001, 0.003]
  ppo:
    num_envs: 8
    lr_sweep: [0.00025, 0.001, 0.003, 0.01]
  ntd:
    num_envs: 8
    lr_sweep: [0.0001, 0.0003, 0.001, 0.003, 0.01, 0.03]
    alpha_w: 0.08
    alpha_v: 0.8
  extended_ntd:
    num_envs: 8
    lr_sweep: [0.0001, 0.0003, 0.001, 0.003, 0.01, 0.03, 0.1]
    alpha_w: 0.08
    alpha_v: 0.8
    alpha_b: 0.008
  lslsd_pg:
    num_envs: 8
    lr_sweep: [0.00001, 0.00003, 0.0001, 0.0003, 0.001, 0.003]
    options:
      beta: 0.992
  nsg:
    num_envs: 8
    lr_sweep: [0.03, 0.1, 0.3, 1.0, 3.0]
    options:
      alpha_w: 0.4
      lsd_beta: 0.992
      mean_forgetting: 0.9992

sweep:
  enabled: true
  seeds: [100]
  frames_fraction: 0.25
logger:
  backend: csv
window: 10
n_points: 50
threads: 1

hydra:
  job:
    name: deep_gym_full
