"""Hydra composition, the train and evaluate entry points, and their error messages."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.evaluate import evaluate
from safe_metarl.evaluation.episodes import compare, load_episodes
from safe_metarl.train import train
from tests.tiny import TINY


def _compose(overrides, name="config"):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(config_name=name, overrides=overrides, return_hydra_config=False)


class TestEntryPoints:
    def test_default_composition(self):
        cfg = _compose([])
        assert (cfg.algo.name, cfg.backbone.name, cfg.task.name) == ("ppo", "gru", "cruise")
        assert cfg.algo.gamma == 0.995 and cfg.algo.clip_epsilon == 0.2
        # the cruise preset (conf/preset/algo_task/ppo_cruise.yaml) over the paper's values
        assert (cfg.algo.lr, cfg.algo.lr_schedule, cfg.algo.lmbda) == (1e-4, "linear", 0.99)
        assert list(cfg.algo.init_scale) == [0.05, 0.05, 0.05, 0.3]
        assert cfg.algo.entropy_coef == 0.0 and cfg.total_frames == 600_000
        docking = _compose(["task=docking"])
        assert docking.algo.lr == 3e-4 and docking.algo.entropy_coef == 0.01
        assert docking.algo.lmbda == 0.95 and docking.total_frames == 300_000

    def test_unknown_choice_lists_valid_ones(self):
        r = subprocess.run(
            [sys.executable, "-m", "safe_metarl.train", "backbone=transformer"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode != 0
        err = r.stderr + r.stdout
        assert "transformer" in err and "gru" in err and "mamba2" in err
        assert "Available options in 'backbone'" in err

    def test_train_then_evaluate_run_dir(self, tmp_path):
        cfg = _compose([*TINY, f"run_dir={tmp_path}", "logger=csv"])
        summary = train(cfg)
        for f in ("config.yaml", "checkpoint.pt", "eval.json", "eval_episodes.npz"):
            assert (tmp_path / f).exists(), f
        per, meta = load_episodes(tmp_path)
        assert meta["episodes"] == 6 and meta["task"] == "cruise" and len(per["fuel"]) == 6
        assert float(per["fuel"].mean()) == pytest.approx(summary["fuel_mean"], rel=1e-12)
        assert (tmp_path / "logs").is_dir()
        assert not list(tmp_path.glob("*partial*"))  # the rollouts' progress, removed
        ev = json.loads((tmp_path / "eval.json").read_text())
        for k in (
            "task",
            "algo",
            "backbone",
            "episodes",
            "bank_seed",
            "fuel_mean",
            "fuel_std",
            "fuel_q1",
            "fuel_q2",
            "fuel_q3",
            "fuel_unit",
            "safe_rate",
            "completion_rate",
            "qp_failure_rate",
        ):
            assert k in ev, k
        assert ev["episodes"] == 6 and 0 <= ev["safe_rate"] <= 1
        assert ev["fuel_q1"] <= ev["fuel_q2"] <= ev["fuel_q3"]
        # re-evaluating the saved run on the same bank reproduces the numbers
        ecfg = _compose(
            ["eval.episodes=6", "progress=false", f"+run_dir_in={tmp_path}"], name="evaluate"
        )
        again = evaluate(ecfg)
        assert again["fuel_mean"] == pytest.approx(summary["fuel_mean"], rel=1e-9)
        assert again["safe_rate"] == summary["safe_rate"]
        per2, meta2 = load_episodes(tmp_path)  # rewritten by evaluate: the same cases, numbers
        assert meta2["bank_digest"] == meta["bank_digest"]
        res = compare((per2, meta2), (per, meta))
        assert res["bank_checked"] and res["fuel_diff_mean"] == 0 and res["safe_a_only"] == 0
        # another bank into out_dir: the run's own eval.json stays as training wrote it
        before = (tmp_path / "eval.json").read_text()
        other = tmp_path / "bank99"
        ocfg = _compose(
            [
                "eval.episodes=6",
                "eval.bank_seed=99",
                "progress=false",
                f"+run_dir_in={tmp_path}",
                f"out_dir={other}",
            ],
            name="evaluate",
        )
        s99 = evaluate(ocfg)
        assert (tmp_path / "eval.json").read_text() == before
        assert json.loads((other / "eval.json").read_text())["bank_seed"] == 99 == s99["bank_seed"]
        assert s99["fuel_mean"] != summary["fuel_mean"]  # other cases, other numbers
        with pytest.raises(ValueError, match="digests"):  # another bank is never paired
            compare(load_episodes(other), (per, meta))

    def test_evaluate_fixed_policy(self, tmp_path):
        cfg = _compose(
            [
                "policy=fixed",
                "eval.episodes=8",
                "progress=false",
                f"output_dir={tmp_path}",
                "task.settings.horizon=50",
            ],
            name="evaluate",
        )
        s = evaluate(cfg)
        assert s["algo"] == "fixed" and s["episodes"] == 8
        assert Path(tmp_path, "eval.json").exists()

    def test_out_dir_needs_a_run(self, tmp_path):
        cfg = _compose(["policy=fixed", "progress=false", f"out_dir={tmp_path}"], name="evaluate")
        with pytest.raises(ValueError, match="out_dir=DIR places a trained run's evaluation"):
            evaluate(cfg)

    def test_evaluate_needs_something(self):
        cfg = _compose(["progress=false"], name="evaluate")
        with pytest.raises(ValueError, match="run_dir"):
            evaluate(cfg)

    def test_bad_settings_key_is_named(self, tmp_path):
        cfg = _compose([*TINY, f"run_dir={tmp_path}", "+task.settings.warp=9"])
        with pytest.raises(ValueError, match="warp"):
            train(cfg)


def _wandb_blob(run_dir: Path, needle: bytes, timeout: float = 60.0) -> bytes:
    """The offline run's records once ``needle`` is in them (wandb's service process may
    still be writing the file when ``finish`` returns on a loaded machine)."""
    import time

    t0 = time.time()
    while True:
        blob = b"".join(p.read_bytes() for p in run_dir.glob("run-*.wandb"))
        if needle in blob or time.time() - t0 > timeout:
            return blob
        time.sleep(0.5)


def test_wandb_offline_run_with_config(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = _compose([*TINY, f"run_dir={tmp_path}", "logger=wandb", "eval.at_end=false"])
    train(cfg)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    # the offline run's records carry the composed config
    blob = _wandb_blob(runs[0], b"clip_epsilon")
    assert b"clip_epsilon" in blob and b"cruise" in blob


def test_wandb_one_offline_run_per_job_grouped_by_sweep(tmp_path):
    sweep = tmp_path / "mysweep"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "safe_metarl.train",
            "-m",
            *TINY,
            "logger=wandb",
            "eval.at_end=false",
            "backbone=mlp",
            "seed=0,1",
            f"hydra.sweep.dir={sweep}",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**__import__("os").environ, "WANDB_MODE": "offline"},
    )
    assert r.returncode == 0, r.stderr[-2000:]
    for seed in (0, 1):
        runs = list((sweep / f"ppo/mlp/cruise/seed{seed}/wandb").glob("offline-run-*"))
        assert len(runs) == 1, seed
        blob = _wandb_blob(runs[0], f"ppo_mlp_cruise_seed{seed}".encode())
        from wandb.proto import wandb_internal_pb2 as pb

        field = pb.RunRecord.DESCRIPTOR.fields_by_name["run_group"].number
        # the run record's group field (tag, length, bytes): the sweep directory's name
        assert bytes([field << 3 | 2, len("mysweep")]) + b"mysweep" in blob
        assert f"ppo_mlp_cruise_seed{seed}".encode() in blob


def test_tensorboard_logger_without_the_package_says_what_to_install(tmp_path, monkeypatch):
    import importlib.util

    from safe_metarl.algos.common import make_logger

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "tensorboard" else real(name, *a),
    )
    cfg = _compose([*TINY, "logger=tensorboard"])
    with pytest.raises(ImportError, match="pip install tensorboard"):
        make_logger(cfg, tmp_path)


def test_bank_saved_to_a_file_and_loaded_back_gives_the_same_evaluation(tmp_path):
    from safe_metarl.evaluation.bank import EvalBank
    from safe_metarl.evaluation.rollout import load_bank

    first = evaluate(
        _compose(
            [
                "task=docking",
                "policy=fixed",
                "eval.episodes=6",
                "progress=false",
                "eval.save_bank=true",
                "task.settings.horizon=50",  # the bank's cases, not whole episodes
                f"output_dir={tmp_path / 'a'}",
            ],
            name="evaluate",
        )
    )
    path = tmp_path / "a" / "bank.npz"
    bank = EvalBank.load(path, task="docking")
    fresh = load_bank(_compose(["task=docking", "eval.episodes=6"]))
    assert torch.equal(bank.x0, fresh.x0) and bank.seed == fresh.seed == 2026
    assert all(torch.equal(bank.params[k], fresh.params[k]) for k in fresh.params)
    again = evaluate(
        _compose(
            [
                "task=docking",
                "policy=fixed",
                "eval.episodes=6",
                "progress=false",
                "eval.bank_seed=1",
                "task.settings.horizon=50",
                f"eval.bank_file={path}",
                f"output_dir={tmp_path / 'b'}",
            ],
            name="evaluate",
        )
    )
    assert again["fuel_mean"] == first["fuel_mean"]  # the file's cases, not bank_seed=1's
    with pytest.raises(ValueError, match="not 'cruise'"):
        load_bank(_compose(["task=cruise", "eval.episodes=6", f"eval.bank_file={path}"]))
    with pytest.raises(ValueError, match=r"set eval\.episodes=6"):
        load_bank(_compose(["task=docking", "eval.episodes=5", f"eval.bank_file={path}"]))
