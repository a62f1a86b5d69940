# LSLSD-PG with the b* baseline (thesis ch. 4.3, eq 4.20/4.23, Algorithm 3) on the MLP actor:
# the average-reward gradient of the continuing chain (every episode end followed by a reset
# transition with reward reset_reward and psi = 0), no gamma and no value critic. LSD basis:
# lsd_features random Fourier features of the scaled observation. beta forgets the statistics
# (the policy moves). The direction is the plain gradient of the per-step average reward, whose
# scale differs by orders of magnitude between the envs; Adam applies it, so that one lr grid
# fits all three. CartPole, seed 0, 2048 frames, lr 0.001: return 26.6 over the first 10
# episodes, 83.6 over the last 10.
algo: lslsd_pg
lr: 0.001
lr_sweep: [0.0003, 0.001, 0.003]
frames_per_batch: 16
optimizer: adam
lsd_features: 32
lsd_bandwidth: 1.0
reset_reward: 0.0
options:
  beta: 0.999
