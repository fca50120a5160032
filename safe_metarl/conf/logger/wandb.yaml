# wandb runs offline by default (no internet here); `logger.mode=online` to sync.
backend: wandb
project: safe_metarl
mode: offline
group: null
