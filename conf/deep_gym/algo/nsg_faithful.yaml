# The recursion as written (no gain bound): the faithful reading of nsg.yaml, kept for
# comparison (seed 1 of CartPole diverges at lr 0.3, docs/results.md).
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
label: "model-free NSG, faithful (max_gain null)"
max_gain: null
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
