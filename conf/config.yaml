# Main job: PG, Kakade's NPG and NSG (exact metrics) on Kakade's two-state MDP and on a
# population of random 10-state MDPs. Every algo runs on every env, each at its own step size
# (conf/algo/*.yaml), chosen by the sweep `python trainers/train.py 'sweep_lrs=[...]'` on
# held-out MDPs.
defaults:
  - base_train
  - env@envs.kakade_two_state: kakade_two_state
  - env@envs.random10: random_mdp
  - algo@algos.pg: pg
  - algo@algos.kakade_npg: kakade_npg
  - algo@algos.nsg: nsg
  - logger: csv
  - _self_

record_every: 1
progress: true
plot: true
