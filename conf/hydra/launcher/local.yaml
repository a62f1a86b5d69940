# Local parallel sweeps with hydra-joblib-launcher (pip install -e ".[launchers]"):
#   python trainers/train.py -m hydra/launcher=local 'envs.random10.seed=range(0,4)'
# Each job is its own process in its own run directory (hydra.sweep.dir/<job number>); the
# package's runs are single-threaded by default (threads=1), so n_jobs = cores is the rule.
defaults:
  - joblib

n_jobs: 2
