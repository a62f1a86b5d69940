# Model-free NSG (NSGLoss, Theorem 3 + LSLSD) vs model-free Kakade NPG (NTDLoss) on the random
# MDPs of ch. 5.5.1, |S| in {3, 10, 20}, one MDP per learner; success = R(theta_T) > 0.95.
# alpha_sweep: each algorithm's alpha per size from a sweep on held-out MDPs (alpha_sweep.csv);
# alpha_sweep=false uses `alphas` as given.
defaults:
  - base_model_free_nsg
  - _self_

alpha_sweep: true

hydra:
  job:
    name: model_free_nsg  # the log file is named after the experiment, not the shared entry module
