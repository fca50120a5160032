"""The study runner: the grid, skipping finished cells, resuming checkpoints (tiny budget)."""

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from safe_metarl import study
from safe_metarl.errors import ConfigError
from safe_metarl.runtime import DEFERRED, NO_EVAL_AFTER_ENV, eval_deferred

GRID = """
budgets: {cruise: 240}
groups:
  - algos: [ppo]
    backbones: [mlp, gru]
    tasks: [cruise]
    seeds: [0]
"""
SMALL = ["experiment=smoke", "checkpoint_every_frames=120", "eval.compare_fixed=false"]


class TestStudy:
    def test_packaged_grid(self):
        cells, _ = study.load_grid()
        names = {c.name for c in cells}
        assert len(names) == len(cells) == 5 * 4 + 3 * 3 + 3 * 4 * 2
        assert "sac/mamba2/inspection/seed0" in names
        assert "sac/gru/docking_adversarial/seed0" not in names  # SAC: cooperative only
        assert "ppo/mlp/inspection/seed2" in names  # the seed study

    def test_rules_add_overrides_to_the_cells_they_match(self, tmp_path):
        grid = tmp_path / "g.yaml"
        rules = (
            "rules:\n"
            "  - tasks: [cruise]\n    overrides: [task.reward.w_goal=10]\n"
            "  - backbones: [gru]\n    overrides: [algo.lr=1e-5]\n"
        )
        grid.write_text(GRID + rules)
        by_name = {c.name: c for c in study.load_grid(grid)[0]}
        assert by_name["ppo/mlp/cruise/seed0"].overrides == ("task.reward.w_goal=10",)
        gru = by_name["ppo/gru/cruise/seed0"]
        assert gru.overrides == ("task.reward.w_goal=10", "algo.lr=1e-5")
        cmd = study.command(gru, tmp_path, ["eval.episodes=4"])
        # the rules before the command line's overrides (the last value wins in Hydra)
        assert cmd[-3:] == ["task.reward.w_goal=10", "algo.lr=1e-5", "eval.episodes=4"]
        grid.write_text(GRID + "rules:\n  - tasks: [cruise]\n    overrides: algo.lr=1\n")
        with pytest.raises(study.ConfigError, match="must be a list of Hydra overrides"):
            study.load_grid(grid)
        grid.write_text(GRID + "rules:\n  - task: [cruise]\n    overrides: [algo.lr=1]\n")
        with pytest.raises(study.ConfigError, match=r"has no key \['task'\]"):
            study.load_grid(grid)

    def test_packaged_rules_reach_docking_and_inspection_only(self):
        by_name = {c.name: c for c in study.load_grid()[0]}
        assert by_name["ppo/gru/cruise/seed0"].overrides == ()
        assert by_name["sac/gru/cruise/seed0"].overrides == ()
        assert by_name["sac/gru/inspection/seed0"].overrides == ()
        for name in ("ppo/mamba2/inspection/seed1", "ppo/mlp/inspection_adversarial/seed0"):
            assert by_name[name].overrides == ("algo.init_scale=0.05", "algo.entropy_coef=0")
        ppo = by_name["ppo/mamba2/docking/seed1"].overrides
        assert "algo.clone.teacher=docking_schedule" in ppo and "filter.slack_weight=1e6" in ppo
        sac = by_name["sac/lstm/docking/seed0"].overrides
        assert "filter.slack_weight=1e6" in sac and not any(o.startswith("algo.") for o in sac)
        # every cell a rule touches composes and passes the config checks
        from hydra import compose, initialize_config_module

        from safe_metarl.validate import check_config

        with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
            for c in by_name.values():
                if c.overrides and c.seed == 0:
                    ov = [f"algo={c.algo}", f"backbone={c.backbone}", f"task={c.task}"]
                    check_config(compose(config_name="config", overrides=[*ov, *c.overrides]))

    def test_unknown_task_budget_is_a_config_error(self, tmp_path):
        bad = tmp_path / "g.yaml"
        bad.write_text(GRID.replace("tasks: [cruise]", "tasks: [cruise, docking]"))
        with pytest.raises(study.ConfigError, match="no budget for task 'docking'"):
            study.load_grid(bad)

    def test_runs_skips_and_resumes(self, tmp_path):
        grid = tmp_path / "g.yaml"
        grid.write_text(GRID)
        root = tmp_path / "runs"
        cells, _ = study.load_grid(grid)
        # a half-run cell: trained to 120 frames with a checkpoint and no eval.json
        half = study.Cell("ppo", "gru", "cruise", 0, 120)
        assert study.run([half], root, 1, [*SMALL, "eval.at_end=false"], False, 5.0, 0.5) == {
            half.name: 0
        }
        assert half.state(root) == "resumable"
        codes = study.run(cells, root, 2, SMALL, False, 5.0, 0.5)
        assert codes == {c.name: 0 for c in cells}
        assert all(c.state(root) == "done" for c in cells)
        log = (half.run_dir(root) / "study.log").read_text()
        assert "resumed from" in log and "at 120 frames" in log
        ev = json.loads((half.run_dir(root) / "eval.json").read_text())
        assert ev["task"] == "cruise" and ev["episodes"] == 8
        assert study.run(cells, root, 2, SMALL, False, 5.0, 0.5) == {}  # nothing left to run

    def test_no_eval_after_defers_the_evaluation_and_the_next_run_does_it(self, tmp_path, capsys):
        root = tmp_path / "runs"
        cell = study.Cell("ppo", "mlp", "cruise", 0, 120)
        past = time.time() - 60.0
        assert study.run([cell], root, 1, SMALL, False, 5.0, 0.5, no_eval_after=past) == {
            cell.name: 0
        }
        d = cell.run_dir(root)
        assert cell.state(root) == "resumable" and not (d / "eval.json").exists()
        assert DEFERRED in (d / "study.log").read_text()
        out = capsys.readouterr().out
        assert f"trained (evaluation deferred) {cell.name}" in out and "FAILED" not in out
        # past the deadline a trained cell is not started again at all
        assert study.run([cell], root, 1, SMALL, False, 5.0, 0.5, no_eval_after=past) == {}
        assert f"skip {cell.name} (trained; evaluation deferred)" in capsys.readouterr().out
        # before it (or without one) the next run resumes straight into the evaluation
        later = time.time() + 3600.0
        assert study.run([cell], root, 1, SMALL, False, 5.0, 0.5, no_eval_after=later) == {
            cell.name: 0
        }
        assert cell.state(root) == "done"
        log = (d / "study.log").read_text()
        assert "at 120 frames" in log and log.count(DEFERRED) == 1

    def test_parse_clock(self):
        now = time.mktime((2026, 12, 24, 23, 0, 0, 0, 0, -1))
        assert study.parse_clock("+90m", now) == now + 5400.0
        assert study.parse_clock("+1.5h", now) == now + 5400.0
        assert study.parse_clock("23:30", now) == now + 1800.0
        assert study.parse_clock("01:30", now) == now + 2.5 * 3600.0  # the nearest 01:30
        assert study.parse_clock("22:30", now) == now - 1800.0  # past: no evaluation starts
        for bad in ("25:00", "12:60", "noon", "+5s", "1230"):
            with pytest.raises(ConfigError, match="HH:MM"):
                study.parse_clock(bad, now)

    def test_a_malformed_deadline_is_refused_before_training(self, monkeypatch):
        monkeypatch.setenv(NO_EVAL_AFTER_ENV, "soon")
        with pytest.raises(ConfigError, match="not a Unix time"):
            eval_deferred()
        monkeypatch.setenv(NO_EVAL_AFTER_ENV, "100")
        assert DEFERRED in eval_deferred(now=101.0) and eval_deferred(now=99.0) is None
        monkeypatch.delenv(NO_EVAL_AFTER_ENV)
        assert eval_deferred() is None

    def test_a_cell_another_runner_holds_is_skipped_and_a_stale_lock_is_taken(self, tmp_path):
        import os
        import socket
        import subprocess
        import sys

        cell = study.Cell("ppo", "mlp", "cruise", 0, 240)
        d = cell.run_dir(tmp_path)
        d.mkdir(parents=True)
        lock = d / study.LOCK
        host = socket.gethostname()
        gone = subprocess.Popen([sys.executable, "-c", "pass"])
        gone.wait()  # a runner that has exited
        other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            alive = [other.pid, study._start_time(other.pid)]
            # the runner is gone but its training process lives on: the cell is held
            lock.write_text(json.dumps({"host": host, "runner": [gone.pid, None], "child": alive}))
            assert cell.state(tmp_path) == "running"
            assert not study.take_lock(d)
            # run() skips it (no process started, nothing to report) and leaves the lock
            assert study.run([cell], tmp_path, 1, SMALL, False, 5.0, 0.1) == {}
            assert json.loads(lock.read_text())["child"] == alive
            # a pid reused by another process (its start time differs) does not hold it
            lock.write_text(json.dumps({"host": host, "runner": [other.pid, "0"], "child": None}))
            assert study.lock_holder(d) is None
            # another host's lock cannot be checked from here: held; so is an unreadable one
            lock.write_text(json.dumps({"host": host + "-x", "runner": [gone.pid, None]}))
            assert cell.state(tmp_path) == "running"
            lock.write_text("{not json")
            assert cell.state(tmp_path) == "running"
            # an older runner's lock, its bare pid: held while that pid lives, then stale
            lock.write_text(str(other.pid))
            assert cell.state(tmp_path) == "running"
            lock.write_text(str(gone.pid))
            assert study.lock_holder(d) is None
            lock.write_text("[1, 2]")  # JSON, but no lock of any runner's: keep off it
            assert cell.state(tmp_path) == "running"
        finally:
            other.kill()
            other.wait()
        # both processes gone: stale, the cell is todo again and can be taken
        lock.write_text(json.dumps({"host": host, "runner": [gone.pid, None], "child": alive}))
        assert study.lock_holder(d) is None and cell.state(tmp_path) == "todo"
        assert study.take_lock(d) and study.lock_holder(d)["runner"][0] == os.getpid()
        assert not study.take_lock(d)  # held (by this runner): one holder at a time
        study.lock_child(d, other.pid)  # a dead child: the live runner still holds it
        assert cell.state(tmp_path) == "running"
        study.release_lock(d)
        assert not lock.exists()

    def test_only_takes_several_globs(self, tmp_path, capsys):
        grid = tmp_path / "g.yaml"
        grid.write_text(GRID)
        argv = ["--config", str(grid), "--root", str(tmp_path), "--list"]
        assert study.main([*argv, "--only", "*/mlp/*", "--only", "*/gru/*"]) == 0
        out = capsys.readouterr().out
        assert "ppo/mlp/cruise/seed0" in out and "ppo/gru/cruise/seed0" in out
        assert study.main([*argv, "--only", "*/mlp/*"]) == 0
        assert "ppo/gru" not in capsys.readouterr().out

    def test_list_shows_where_an_unfinished_cell_stands(self, tmp_path, capsys):
        grid = tmp_path / "g.yaml"
        grid.write_text(GRID)
        d = study.Cell("ppo", "gru", "cruise", 0, 240).run_dir(tmp_path)
        d.mkdir(parents=True)
        log = "[t][safe_metarl.train][INFO] - frames 120/240 (50%) | 3 fps | return 1.0\n"
        (d / "train.log").write_text(log)
        argv = ["--config", str(grid), "--root", str(tmp_path), "--list", "--only", "*/gru/*"]
        assert study.main(argv) == 0
        assert "ppo/gru/cruise/seed0  (frames 120/240)" in capsys.readouterr().out
        (d / "train.log").write_text(log + "[t] - frames 240/240 (100%) | 3 fps\n"
                                     "[t] - trained 240 frames in 1m (3 fps)\n")  # fmt: skip
        assert study.main(argv) == 0
        assert "(frames 240/240, evaluating)" in capsys.readouterr().out
        assert study.progress_line(tmp_path / "nowhere") == ""


@pytest.fixture
def repo(tmp_path, monkeypatch):
    """A fresh git repository as the working directory; returns `git(*args) -> stdout`."""

    def git(*a):
        return subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True,
                              text=True).stdout  # fmt: skip

    git("init", "-q")
    git("config", "user.email", "t@t")
    git("config", "user.name", "t")
    monkeypatch.chdir(tmp_path)
    return git


def test_commit_cell_commits_small_files_and_the_fixed_baselines(repo):
    git = repo
    cell = study.Cell("ppo", "mlp", "cruise", 0, 240)
    d = cell.run_dir(Path("results/study"))
    d.mkdir(parents=True)
    (d / "eval.json").write_text("{}")
    (d / "eval_episodes.npz").write_bytes(b"3")  # each case's results: kept
    (d / "trajectories.npz").write_bytes(b"4")  # a rollout: not kept
    (d / "checkpoint.pt").write_bytes(b"0" * (2 * 2**20))  # over the 1 MB limit below
    cache = Path("results/fixed_cache")
    cache.mkdir(parents=True)
    (cache / "cruise-abc.pt").write_bytes(b"1")
    # a rollout in progress, as PartialRollout names it: not kept
    (cache / "cruise-abc.partial-0123456789abcdef.pt").write_bytes(b"2")
    study.commit_cell(cell, Path("results/study"), max_ckpt_mb=1.0, cache=cache)
    files = set(git("ls-files").split())
    assert files == {
        str(d / "eval.json"),
        str(d / "eval_episodes.npz"),
        "results/fixed_cache/cruise-abc.pt",
    }
    assert "Study: ppo/mlp/cruise/seed0 finished" in git("log", "-1", "--format=%s")


def test_progress_commits_checkpoints_and_partials_then_the_finish_removes_them(repo):
    git = repo
    root = Path("results/study")
    cell = study.Cell("ppo", "gru", "inspection", 0, 240)
    d = cell.run_dir(root)
    (d / "logs").mkdir(parents=True)
    (d / "config.yaml").write_text("a: 1\n")
    (d / "study.log").write_text("frames 120\n")
    (d / "logs" / "return.csv").write_text("1,2\n")
    (d / "checkpoint.pt").write_bytes(b"0" * 1000)
    (d / "eval.partial-0123456789abcdef.pt").write_bytes(b"1" * 1000)
    (d / "trajectories.npz").write_bytes(b"4")  # never
    (d / "eval.partial-fedcba9876543210.pt").write_bytes(b"2" * (2 * 2**20))  # over 1 MB
    seen: dict[str, float] = {}
    assert study.commit_progress(cell, root, 1.0, seen)
    assert set(git("ls-files").split()) == {
        str(d / n)
        for n in ("config.yaml", "study.log", "logs/return.csv", "checkpoint.pt",
                  "eval.partial-0123456789abcdef.pt")
    }  # fmt: skip
    assert git("log", "-1", "--format=%s").strip() == (
        "Study: ppo/gru/inspection/seed0 in progress (checkpoint.pt, eval.partial)"
    )
    n = len(git("log", "--format=%H").split())
    assert not study.commit_progress(cell, root, 1.0, seen)  # nothing changed: no commit
    assert len(git("log", "--format=%H").split()) == n
    # the checkpoint moves on: committed again, the partial untouched
    (d / "checkpoint.pt").write_bytes(b"3" * 1000)
    os.utime(d / "checkpoint.pt", (1, 1))
    assert study.commit_progress(cell, root, 1.0, seen)
    assert git("show", "--name-only", "--format=", "HEAD").split() == [str(d / "checkpoint.pt")]
    # the run finishes: its evaluation removes the partial, the finish commit records it;
    # the checkpoint, over the finish limit but tracked, is committed in its final state
    (d / "eval.partial-0123456789abcdef.pt").unlink()
    (d / "eval.json").write_text("{}")
    (d / "checkpoint.pt").write_bytes(b"5" * 1000)
    study.commit_cell(cell, root, max_ckpt_mb=0.0001, max_progress_mb=1.0)
    files = set(git("ls-files").split())
    assert str(d / "eval.json") in files and str(d / "checkpoint.pt") in files
    assert git("show", f"HEAD:{d / 'checkpoint.pt'}") == "5" * 1000
    assert not any("partial" in f for f in files)
    assert git("status", "--porcelain", "--", str(d)).split() == [
        "??",
        str(d / "eval.partial-fedcba9876543210.pt"),
        "??",
        str(d / "trajectories.npz"),
    ]


def test_commit_progress_command_commits_resumable_cells(repo, tmp_path, capsys):
    grid = tmp_path / "g.yaml"
    grid.write_text(GRID)
    cells, _ = study.load_grid(grid)
    d = cells[0].run_dir(Path("runs"))
    d.mkdir(parents=True)
    (d / "checkpoint.pt").write_bytes(b"0")
    assert study.main(["--root", "runs", "--config", str(grid), "--commit-progress"]) == 0
    out = capsys.readouterr().out
    assert f"committed {cells[0].name}" in out
    assert study.main(["--root", "runs", "--config", str(grid), "--commit-progress"]) == 0
    assert f"unchanged {cells[0].name}" in capsys.readouterr().out
    for flag in ("--max-progress-mb", "--progress-every-min"):
        with pytest.raises(SystemExit) as e:  # a ConfigError: one line and exit 2
            study.main(["--root", "runs", "--config", str(grid), flag, "-1", "--list"])
        assert e.value.code == 2
        assert f"{flag} must be >= 0" in capsys.readouterr().err
