"""Every cell of the algo x backbone x task grid composes and builds (no training)."""

import itertools
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_module

from safe_metarl.algos import algo_names, get_algo
from safe_metarl.envs import task_names
from safe_metarl.modules.registry import backbone_names
from safe_metarl.validate import check_config

# hidden 32: Mamba2 on inspection has heads of 64 channels (expand 2 x 32)
SMALL = ["num_envs=2", "backbone.hidden_size=32", "backbone.mlp_cells=[8]", "logger=none"]


@pytest.mark.parametrize(
    "algo,backbone,task", list(itertools.product(algo_names(), backbone_names(), task_names()))
)
def test_cell_builds(algo, backbone, task):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(
            config_name="config",
            overrides=[f"algo={algo}", f"backbone={backbone}", f"task={task}", *SMALL],
        )
    check_config(cfg)
    a = get_algo(algo).from_config(cfg)
    assert a.env.batch_size == (2,)
    assert a.actor is not None and a.frames == 0


@pytest.mark.slow  # ~1 min; `make test-slow`
def test_smoke_experiment_runs_every_cell(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "safe_metarl.train",
            "-m",
            "experiment=smoke",
            f"hydra.sweep.dir={tmp_path}",
            "total_frames=120",
            "eval.episodes=3",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    n_cells = len(algo_names()) * len(backbone_names())
    assert len(list(tmp_path.rglob("eval.json"))) == n_cells, r.stdout[-2000:]
