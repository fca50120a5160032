# @package _global_
# The paper's whole study: 5 tasks x 3 sequence models x 2 algorithms, one seed per cell,
# about 20 million frames each (Experimental Setup), evaluated on the 500-case banks.
#   python -m safe_metarl.train -m experiment=paper                          # here, one by one
#   python -m safe_metarl.train -m experiment=paper hydra/launcher=local     # joblib, all cores
#   python -m safe_metarl.train -m experiment=paper hydra/launcher=slurm hydra.launcher.partition=P
# More seeds: append `seed=0,1,2`. The MLP baseline: `backbone=mlp` (not in the paper's grid).
# Per-task network sizes, rollout lengths, burn-in and learning rates come from conf/preset/.
total_frames: 20_000_000
num_envs: 32
checkpoint_every_frames: 500_000
progress: false            # one line per log interval in cluster logs instead of a bar
eval:
  episodes: 500
  bank_seed: 2026
  at_end: true
hydra:
  sweeper:
    params:
      algo: ppo,sac
      backbone: lstm,gru,mamba2
      task: ${tasks:}        # every registered task (safe_metarl.envs.registry)
      seed: "0"
  sweep:
    dir: multirun/paper
