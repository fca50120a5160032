# Slurm through Hydra's submitit launcher (`pip install 'safe-metarl[launchers]'`):
#   python -m safe_metarl.train -m experiment=paper hydra/launcher=slurm \
#       hydra.launcher.partition=gpu hydra.launcher.timeout_min=720
# Each job is one grid cell. On preemption or time-out Slurm signals USR2 `signal_delay_s`
# before the kill; training checkpoints at the next batch and submitit requeues the job,
# which resumes from that checkpoint (resume=true), up to `max_num_timeout` times.
defaults:
  - submitit_slurm

timeout_min: 720            # 12 h per job (a 20M-frame cell takes a few hours on one GPU)
cpus_per_task: 4
gpus_per_node: 1
mem_gb: 16
nodes: 1
tasks_per_node: 1
signal_delay_s: 120         # USR2 this long before the time limit: time to checkpoint
max_num_timeout: 10         # requeues after preemption / time-out
array_parallelism: 64
partition: null             # your cluster's partition (hydra.launcher.partition=...)
account: null
setup: null                 # e.g. ["module load cuda", "source .venv/bin/activate"]
