# TorchRL's A2CLoss on GAE advantages (sota-implementations/a2c layout): one Adam step on each
# 64-frame batch, entropy bonus 0.01, value coefficient 0.5, gradient norm clipped at 0.5.
algo: a2c
lr: 0.001
lr_sweep: [0.0003, 0.001, 0.003]
frames_per_batch: 64
gamma: 0.99
gae_lambda: 0.95
epochs: 1
minibatches: 1
entropy_coeff: 0.01
critic_coeff: 0.5
loss_critic_type: l2
max_grad_norm: 0.5
