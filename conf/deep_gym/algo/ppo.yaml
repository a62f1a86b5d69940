# TorchRL's ClipPPOLoss, CleanRL's classic-control settings: 512-frame batches, 4 epochs x 4
# minibatches, clip 0.2, normalized advantages, entropy 0.01, value coefficient 0.5, GAE
# (0.99, 0.95), Adam (eps 1e-5), gradient norm clipped at 0.5.
algo: ppo
lr: 0.00025
lr_sweep: [0.00025, 0.001, 0.003]
frames_per_batch: 512
gamma: 0.99
gae_lambda: 0.95
epochs: 4
minibatches: 4
clip_epsilon: 0.2
normalize_advantage: true
entropy_coeff: 0.01
critic_coeff: 0.5
loss_critic_type: l2
max_grad_norm: 0.5
