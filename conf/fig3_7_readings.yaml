# Figure 3.7 (thesis 3.2.5) under both readings of the reward's velocity scale (the printed
# 50*pi and 5*pi, see torchrl_nsg/envs/pendulum.py): NTD and Kimura's AC, 30 runs per setting,
# meta-parameters of Table 3.4 (as conf/fig3_7.yaml). The two readings of one algorithm train
# as one population of 60 learners (velocity_scale is per learner).
#   python trainers/fig3_7.py --config-name fig3_7_readings
defaults:
  - base_pendulum
  - _self_

figure: fig3_7
algos:
  NTD_50pi:
    algo: ntd
    rbf: [15, 15]
    gamma: 0.98
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_w: 0.0
    lam_v: 0.95
    velocity_scale: 157.07963267948966  # 50 pi
  NTD_5pi:
    algo: ntd
    rbf: [15, 15]
    gamma: 0.98
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_w: 0.0
    lam_v: 0.95
    velocity_scale: 15.707963267948966  # 5 pi
  AC_50pi:
    algo: kimura_ac
    rbf: [15, 15]
    gamma: 0.98
    alpha_theta: 0.0007
    alpha_v: 0.05
    lam_w: 0.0
    lam_v: 0.95
    velocity_scale: 157.07963267948966
  AC_5pi:
    algo: kimura_ac
    rbf: [15, 15]
    gamma: 0.98
    alpha_theta: 0.0007
    alpha_v: 0.05
    lam_w: 0.0
    lam_v: 0.95
    velocity_scale: 15.707963267948966

hydra:
  job:
    name: fig3_7
