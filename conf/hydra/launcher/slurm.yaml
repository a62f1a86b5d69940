# Slurm sweeps with hydra-submitit-launcher (pip install -e ".[launchers]"):
#   python trainers/fig5_3.py -m hydra/launcher=slurm hydra.launcher.partition=<yours> \
#       protocol=thesis,safeguarded
# One Slurm job per sweep point, one task of one CPU each (the runs are single-threaded by
# default); raise timeout_min for thesis-scale runs (see the README's wall-time table). A job
# that Slurm kills can be requeued or rerun: every entry point resumes from its checkpoints.
defaults:
  - submitit_slurm

timeout_min: 240
cpus_per_task: 1
tasks_per_node: 1
mem_gb: 4
nodes: 1
partition: null
