# Algorithm 3's constants (figs 3.13-3.15; thesis 3.4.2 names k, c_max, chi_max and e_max but
# gives no values): the stable variant (max_gain=1) of conf/fig3_13.yaml's adjusted_alg3 with
# c_max in {0.05 (fig3_13's), 0.2, 0.5, 1} and, at c_max 0.05, c_-1 started at 10 instead of
# c_max (above every early block's c-hat, so the first blocks read as decreases). The five
# settings differ only in c_max / c_init and train as one population of 5 x runs learners.
#   python trainers/fig3_13.py --config-name fig3_13_constants
defaults:
  - base_pendulum
  - _self_

figure: fig3_13
runs: 10
episodes: 1000
tail: 50
compile_env: true
compile: true
algos:
  c_max_005:
    algo: extended_ntd
    rbf: [5, 5]
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_v: 0.95
    alpha_b: 0.0001
    n_hidden: 3
    max_hidden: 30
    adjust_hidden: true
    k: 1000
    chi_max: 3
    e_max: 10
    max_gain: 1.0
    c_max: 0.05
  c_max_02:
    algo: extended_ntd
    rbf: [5, 5]
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_v: 0.95
    alpha_b: 0.0001
    n_hidden: 3
    max_hidden: 30
    adjust_hidden: true
    k: 1000
    chi_max: 3
    e_max: 10
    max_gain: 1.0
    c_max: 0.2
  c_max_05:
    algo: extended_ntd
    rbf: [5, 5]
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_v: 0.95
    alpha_b: 0.0001
    n_hidden: 3
    max_hidden: 30
    adjust_hidden: true
    k: 1000
    chi_max: 3
    e_max: 10
    max_gain: 1.0
    c_max: 0.5
  c_max_1:
    algo: extended_ntd
    rbf: [5, 5]
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_v: 0.95
    alpha_b: 0.0001
    n_hidden: 3
    max_hidden: 30
    adjust_hidden: true
    k: 1000
    chi_max: 3
    e_max: 10
    max_gain: 1.0
    c_max: 1.0
  c_max_005_c_init_10:
    algo: extended_ntd
    rbf: [5, 5]
    beta: 0.99997
    alpha_theta: 0.001
    alpha_w: 0.005
    alpha_v: 0.05
    lam_v: 0.95
    alpha_b: 0.0001
    n_hidden: 3
    max_hidden: 30
    adjust_hidden: true
    k: 1000
    chi_max: 3
    e_max: 10
    max_gain: 1.0
    c_max: 0.05
    c_init: 10.0

hydra:
  job:
    name: fig3_13_constants
