backend: tensorboard
project: safe_metarl
