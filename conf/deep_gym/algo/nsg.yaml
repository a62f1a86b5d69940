# Model-free NSG (thesis ch. 5.4, inversion-free "gradient" estimator: w follows the
# regression of r - R_hat on psi + sqrt(iota) L_hat(s)) on the MLP actor, gamma-free like
# lslsd_pg.yaml (the same continuing chain and LSD basis); theta := theta + lr * w (SGD), as
# NTD's natural direction. iota = 1 (NSG's metric F_sa); lsd_beta forgets the LSD critic's
# statistics. The average-reward natural direction is small where the reward varies only at the
# resets (CartPole: r = 1 but for the reset's 0; |w| ~ 0.02 per 16-frame batch at the start), so
# its lr grid sits two decades above NTD's: CartPole, seed 0, 4096 frames (final return over the
# last 10 episodes; random policy ~22): lr 0.0003 / 0.001 -> 25.7 (the actor barely moves),
# 0.03 -> 27.5, 0.3 -> 60.2.
algo: nsg
lr: 0.3
lr_sweep: [0.1, 0.3, 1.0]
frames_per_batch: 16
optimizer: sgd
lsd_features: 32
lsd_bandwidth: 1.0
reset_reward: 0.0
options:
  iota: 1.0
  alpha_w: 0.05
  beta: 1.0
  mean_forgetting: 0.9999
  lsd_beta: 0.999
# Stability option beyond the thesis (docs/design.md, *Stability options*): the per-step gain
# of the inversion-free w recursion bounded at 1. CartPole, 8192 frames, lr 0.3: seed 1 diverged
# without it (final return 38) and ends at 104 with it; seed 0 is unchanged (56);
# nsg_faithful.yaml runs without.
max_gain: 1.0
