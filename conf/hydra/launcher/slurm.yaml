# SLURM through submitit: `pip install -e '.[slurm]'`, then `-m hydra/launcher=slurm ...`.
# Adjust partition and resources to your cluster.
defaults:
  - submitit_slurm

partition: null
timeout_min: 120
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
array_parallelism: 64
