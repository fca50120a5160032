# Local parallel jobs through Hydra's joblib launcher (`pip install 'safe-metarl[launchers]'`):
#   python -m safe_metarl.train -m experiment=smoke hydra/launcher=local
# Every job sets torch to `threads` threads (1 by default), so n_jobs = cores is right.
defaults:
  - joblib

n_jobs: -1                  # one job per core
backend: loky
