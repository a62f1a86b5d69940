# Extended NTD (thesis ch. 3.3, Fig. 3.9): NTD with the baseline adjuster B(s) = b^T phi(s) on
# the critic's random features; otherwise the settings of ntd.yaml.
# alpha_b 0.001: B's update is weighted by |psi|^2, which reaches 1e3-1e4 on Pendulum's
# saturating TanhNormal: with alpha_b = 0.01 and lr 0.01 it diverged there within 512 frames,
# with 0.001 and lr 0.003 not within 2048 (short checks, seed 0). CartPole, seed 100,
# 10240 frames, lr 0.003: final return 101.
algo: extended_ntd
lr: 0.003
lr_sweep: [0.001, 0.003, 0.01]
frames_per_batch: 16
gamma: 0.99
lam_w: 0.0
beta: 1.0
alpha_w: 0.05
normalize_step: true
norm_forgetting: 0.9999
alpha_b: 0.001
lam_b: 0.0
alpha_v: 0.1
lam_v: 0.0
critic_features: 256
critic_bandwidth: 1.0
optimizer: sgd
# Stability option beyond the thesis (docs/design.md, *Stability options*): the per-step gain
# of the LMS recursions (w, the TD critic, extended NTD's B) bounded at 1. Without it the
# policy collapses on CartPole (w overflows, docs/results.md); *_faithful.yaml runs without.
max_gain: 1.0
