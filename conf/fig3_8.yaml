# Figure 3.8 (thesis 3.2.5): pendulum swing-up, rough 3x3 RBF critic; NTD at
# lambda_w in {0, .95, .99, 1} (Table 3.4), 30 runs each; divergence rates per lambda_w.
defaults:
  - base_pendulum
  - _self_

figure: fig3_8
algos:
  lam_w_0:
    algo: ntd
    rbf: [3, 3]
    beta: 0.99999
    alpha_theta: 0.0001
    alpha_w: 0.0002
    alpha_v: 0.02
    lam_w: 0.0
    lam_v: 0.02
  lam_w_095:
    algo: ntd
    rbf: [3, 3]
    beta: 0.99999
    alpha_theta: 0.0001
    alpha_w: 0.0005
    alpha_v: 0.02
    lam_w: 0.95
    lam_v: 0.02
  lam_w_099:
    algo: ntd
    rbf: [3, 3]
    beta: 0.99999
    alpha_theta: 0.0001
    alpha_w: 0.001
    alpha_v: 0.02
    lam_w: 0.99
    lam_v: 0.02
  lam_w_1:
    algo: ntd
    rbf: [3, 3]
    beta: 0.99999
    alpha_theta: 0.0001
    alpha_w: 0.001
    alpha_v: 0.02
    lam_w: 1.0
    lam_v: 0.02

hydra:
  job:
    name: fig3_8
