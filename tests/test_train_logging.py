"""What a training run logs: one call per iteration, the config as hparams, no constants
as series, periodic evaluation, progress lines in Hydra's `train.log`, and the logger's
package checked before the run directory is written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from safe_metarl.algos import common
from safe_metarl.train import train
from tests.tiny import TINY


def _compose(overrides):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(config_name="config", overrides=overrides)


def _series(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    out = {}
    for f in (run_dir / "logs" / "scalars").rglob("*.csv"):
        name = f.relative_to(run_dir / "logs" / "scalars").with_suffix("").as_posix()
        rows = [r.split(",") for r in f.read_text().split()]
        out[name] = [(int(float(s)), float(v)) for s, v in rows]
    return out


def test_one_log_call_per_iteration_and_no_constants(tmp_path, monkeypatch):
    from torchrl.record.loggers import CSVLogger

    calls = []
    real = CSVLogger.log_metrics

    def spy(self, metrics, step=None, **kw):
        calls.append((step, set(metrics)))
        return real(self, metrics, step=step, **kw)

    monkeypatch.setattr(CSVLogger, "log_metrics", spy)
    cfg = _compose(
        [
            *TINY,
            "total_frames=360",
            f"run_dir={tmp_path}",
            "algo.lr_schedule=constant",
            "filter.margin=none",
        ]
    )
    train(cfg)
    # three iterations and the final evaluation: four calls (four wandb history rows)
    assert [s for s, _ in calls] == [120, 240, 360, 360]
    assert {"train/reward_mean", "loss/critic", "time/fps"} <= calls[0][1]
    assert calls[-1][1] >= {"eval/fuel_mean", "eval/safe_rate", "eval/return_mean"}
    series = _series(tmp_path)
    for constant in (
        "train/lr",  # constant schedule
        "loss/entropy",  # the cruise preset has no entropy bonus
        "safety/margin_mean",  # filter.margin=none: zero at every step
        "eval/seed",
        "eval/episodes",
        "eval/bank_seed",
        "eval/frames",
    ):
        assert constant not in series, constant
    assert [s for s, _ in series["train/reward_mean"]] == [120, 240, 360]
    # the config is in the log once, as text
    (text,) = (tmp_path / "logs" / "texts").glob("hparams*.txt")
    assert "clip_epsilon" in text.read_text()


def test_wandb_gets_one_history_row_per_iteration(tmp_path, monkeypatch):
    import wandb

    rows = []
    real = wandb.sdk.wandb_run.Run.log

    def spy(self, data, *a, **kw):
        rows.append(dict(data))
        return real(self, data, *a, **kw)

    monkeypatch.setattr(wandb.sdk.wandb_run.Run, "log", spy)
    monkeypatch.setenv("WANDB_MODE", "offline")
    cfg = _compose([*TINY, "total_frames=240", f"run_dir={tmp_path}", "logger=wandb"])
    train(cfg)
    # every call commits one row (no explicit step): 2 iterations + the final evaluation
    assert len(rows) == 3
    assert "train/reward_mean" in rows[0] and "eval/fuel_mean" in rows[2]
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    assert "clip_epsilon" in (runs[0] / "files" / "config.yaml").read_text()


def test_tensorboard_gets_hparams_and_the_resolved_config(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = _compose([*TINY, f"run_dir={tmp_path}", "logger=tensorboard"])
    train(cfg)
    tags = {"scalars": set(), "text": set(), "plugins": set()}
    for d in {p.parent for p in (tmp_path / "tb").rglob("events.out.tfevents.*")}:
        acc = EventAccumulator(str(d), size_guidance={"tensors": 0})
        acc.Reload()
        tags["scalars"] |= set(acc.Tags()["scalars"])
        tags["text"] |= set(acc.Tags()["tensors"])
        tags["plugins"] |= set(acc.PluginTagToContent("hparams"))
    assert {"train/reward_mean", "eval/fuel_mean"} <= tags["scalars"]
    assert "_hparams_/session_start_info" in tags["plugins"]
    assert any(t.startswith("config") for t in tags["text"])


def test_missing_logger_package_is_reported_before_the_run_directory(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "tensorboard" else real(name, *a),
    )
    run_dir = tmp_path / "run"
    cfg = _compose([*TINY, f"run_dir={run_dir}", "logger=tensorboard"])
    with pytest.raises(common.MissingLoggerError, match=r"safe-metarl\[tensorboard\]") as e:
        train(cfg)
    assert "\n" not in str(e.value)
    assert isinstance(e.value, ImportError) and isinstance(e.value, common.ConfigError)
    assert not run_dir.exists()


def test_periodic_evaluation_is_logged_and_does_not_change_training(tmp_path):
    base = [*TINY, "total_frames=480", "eval.compare_fixed=false"]
    plain = train(_compose([*base, f"run_dir={tmp_path / 'plain'}"]))
    periodic = train(
        _compose(
            [
                *base,
                f"run_dir={tmp_path / 'periodic'}",
                "eval.every_frames=200",
                "eval.periodic_episodes=3",
            ]
        )
    )
    series = _series(tmp_path / "periodic")
    # due at 200 (run at 240, the batch that crosses it) and 400 (at 480: the last batch,
    # where the final evaluation on the full bank stands in for it)
    assert [s for s, _ in series["eval/return_mean"]] == [240, 480]
    assert "time/eval_s" in series
    assert [s for s, _ in series["time/eval_s"]] == [240]
    for d in (plain, periodic):
        d.pop("train_seconds")
    assert periodic == plain  # the periodic evaluation leaves training's random streams alone


def test_train_log_holds_the_progress_lines(tmp_path):
    run_dir = tmp_path / "run"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "safe_metarl.train",
            *TINY,
            "total_frames=240",
            "progress=true",  # stdout is a pipe here: lines instead of a bar
            "progress_interval_s=0",
            f"hydra.run.dir={run_dir}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    log = (run_dir / "train.log").read_text()
    for line in ("frames 120/240 (50%)", "frames 240/240 (100%)", "trained 240 frames", "safe"):
        assert line in log, line
    assert "run directory:" in log and "fuel" in log  # the evaluation row
    assert "frames 120/240 (50%)" in r.stdout  # and on the (piped) console
    assert json.loads((run_dir / "eval.json").read_text())["frames"] == 240


def test_rollout_stats_count_a_goal_as_safe():
    """A docked episode terminates as well: it is neither unsafe nor a QP failure."""
    import torch
    from tensordict import TensorDict

    from safe_metarl.train import _rollout_stats

    B, T = 3, 2
    done = torch.tensor([[False, True], [True, False], [False, True]]).unsqueeze(-1)
    status = torch.zeros(B, T, 1, dtype=torch.int64)
    status[1, 0] = 1  # env 1 ends in a QP failure
    h = torch.full((B, T, 1), 0.1, dtype=torch.float64)
    h[2, 1] = -0.1  # env 2 leaves the safe set
    nxt = TensorDict(
        {
            "done": done,
            "terminated": done.clone(),  # env 0 docked
            "reward": torch.zeros(B, T, 1),
            "episode_reward": torch.ones(B, T, 1),
            "qp_status": status,
            "h": h,
            "iccbf": torch.zeros(B, T, 3),
            "gains": torch.ones(B, T, 4),
            "thrust": torch.zeros(B, T, 2),
        },
        [B, T],
    )
    data = TensorDict({"next": nxt}, [B, T])
    s = _rollout_stats(data, 0.1, with_margin=False, has_goal=True)
    assert s["train/safe_rate"] == pytest.approx(1 / 3)
    assert s["train/goal_rate"] == pytest.approx(1 / 3)
    assert "train/goal_rate" not in _rollout_stats(data, 0.1, with_margin=False)
    # under qp_failure="continue" a failed QP ends nothing: env 1's terminated last step
    # with a failed QP and h >= 0 is a goal (the goal ends the episode either way)
    c = _rollout_stats(data, 0.1, with_margin=False, has_goal=True, qp_failure="continue")
    assert c["train/safe_rate"] == pytest.approx(2 / 3)  # h < 0 only
    assert c["train/goal_rate"] == pytest.approx(2 / 3)
