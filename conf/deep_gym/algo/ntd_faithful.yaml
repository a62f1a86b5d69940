# The thesis's recursion as printed (no gain bound): the faithful reading of
# ntd.yaml, kept for comparison (its policy collapses on CartPole, docs/results.md).
# NTD (thesis ch. 3.2, Table 3.1, gradient estimator) on the MLP actor through
# ActorScorePolicy: 16-step slices consumed step by step, then theta := theta + lr * w_hat (SGD).
# Value critic: TD(lambda_v) on 256 fixed random Fourier features of the scaled observation.
# lr: alpha_theta 0.003 from a sweep on seed 100 (not a table seed), CartPole, 10240 frames
# (final return over the last 10 episodes): 0.001 -> 98, 0.003 -> 130, 0.01 -> 10 and 0.03 -> 9
# (larger steps saturate the policy into one action within a few thousand frames).
algo: ntd
label: "NTD, faithful (max_gain null)"
max_gain: null
lr: 0.003
lr_sweep: [0.001, 0.003, 0.01]
frames_per_batch: 16
gamma: 0.99
lam_w: 0.0
beta: 1.0
# alpha_w 0.01 (was 0.05): with max_gain 1, CartPole, 100k frames, final return (last 10
# episodes) at 0.05 / 0.01: seed 100 (not a table seed) 442 at 60k frames / 467, seed 7 414 / 480,
# seed 0 - / 222 (docs/results.md, *Stable NTD on the MLP actor*).
alpha_w: 0.01
normalize_step: true
norm_forgetting: 0.9999
alpha_v: 0.1
lam_v: 0.0
critic_features: 256
critic_bandwidth: 1.0
optimizer: sgd
