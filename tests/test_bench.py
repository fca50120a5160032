"""The benchmarks keep working (``--quick``); their figures are not asserted here.

Each test checks a subcommand's JSON structure and that every ``ratio*`` field is a
positive finite number, never a speed.
"""

import json
import math

import pytest

from safe_metarl.bench import main
from safe_metarl.bench.common import PeakMemory, time_adaptive
from safe_metarl.envs.registry import task_names


def _positive_finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _ratios(obj):
    """Every value of a key starting with ``ratio`` anywhere in ``obj``."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k.startswith("ratio") and not isinstance(v, (dict, list)):
                yield k, v
            else:
                yield from _ratios(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _ratios(v)


def _check_common(res: dict) -> None:
    assert res["wall_s"] > 0
    assert res["machine"]["cores"] >= 1
    assert res["machine"]["cpu"]
    json.dumps(res)  # the JSON printed is the dict returned


class TestHelpers:
    def test_time_adaptive_respects_min_reps(self):
        calls = []
        t = time_adaptive(lambda: calls.append(1), budget_s=0.0, min_reps=4, warmup=2)
        assert t.reps == 4 and len(calls) == 6 and t.seconds >= 0

    def test_time_adaptive_counts_cpu_not_waiting(self):
        import time

        def spin_then_sleep():
            t0 = time.process_time()
            while time.process_time() - t0 < 0.02:  # 20 ms of CPU
                pass
            time.sleep(0.05)  # 50 ms of waiting, no CPU

        t = time_adaptive(spin_then_sleep, budget_s=0.0, min_reps=3, warmup=0)
        assert t.seconds >= 0.07
        assert 0.02 <= t.cpu_seconds < 0.05  # the CPU it used, not the time it waited

    def test_peak_memory_sees_a_torch_allocation(self):
        import torch

        with PeakMemory() as mem:
            x = torch.ones(64 << 20, dtype=torch.uint8)  # 64 MiB
            x[::4096] = 2  # touch every page
        del x
        if mem.method == "vmhwm":
            assert mem.delta_mb > 32


class TestBench:
    def test_margin_quick(self):
        res = main(["margin", "--quick"])
        rows = res["results"]
        assert [(r["task"], r["batch"]) for r in rows] == [("cruise", 4), ("docking", 4)]
        assert all(r["ms_da"] > 0 and r["ms_none"] > 0 for r in rows)
        assert all(abs(r["ratio"] - r["ms_da"] / r["ms_none"]) < 1e-12 for r in rows)
        assert all(r["cpu_ms_da"] > 0 and r["cpu_ms_none"] > 0 for r in rows)
        assert all(abs(r["cpu_ratio"] - r["cpu_ms_da"] / r["cpu_ms_none"]) < 1e-12 for r in rows)
        assert all(r["expansion"] == "compact" and "cpu_speedup_vs_dense" not in r for r in rows)

    def test_margin_quick_dense(self):
        rows = main(["margin", "--quick", "--tasks", "docking", "--dense"])["results"]
        assert [r["expansion"] for r in rows] == ["compact", "dense"]
        compact, dense = rows
        assert dense["cpu_speedup_vs_dense"] == 1.0
        ratio = dense["cpu_ms_da"] / compact["cpu_ms_da"]
        assert abs(compact["cpu_speedup_vs_dense"] - ratio) < 1e-12

    def test_allocator_quick(self):
        res = main(["allocator", "--quick"])
        (row,) = res["results"]
        assert (row["task"], row["batch"], row["margin"]) == ("cruise", 4, "da")
        assert row["ms_system"] > 0 and row["ms_tuned"] > 0
        assert abs(row["speedup"] - row["ms_system"] / row["ms_tuned"]) < 1e-12
        assert res["machine"]["allocator"].startswith("allocator:")
        assert "2 processes per task (system, tuned)" in res["note"]  # --quick: one pair

    def test_filter_quick(self):
        res = main(["filter", "--quick", "--backends", "clarabel"])
        _check_common(res)
        assert res["per_env_loop_steps_per_s"] > 0
        assert {r["batch"] for r in res["results"]} == {1, 8}
        assert all(_positive_finite(r["ratio"]) for r in res["results"])

    def test_env_quick(self, tmp_path):
        out = tmp_path / "env.json"
        res = main(["env", "--quick", "--json", str(out)])
        _check_common(res)
        assert json.loads(out.read_text())["settings"] == res["settings"]
        tasks = task_names()  # every registered task by default
        assert [t["task"] for t in res["tasks"]] == tasks
        assert all(_positive_finite(r["per_env_loop_steps_per_s"]) for r in res["loop"])
        cells = {(r["task"], r["backend"], r["batch"]) for r in res["results"]}
        assert cells == {(t, b, n) for t in tasks for b in ("batched", "clarabel") for n in (1, 8)}
        for r in res["results"]:
            assert not r.get("skipped"), r
            assert _positive_finite(r["ratio"]) and _positive_finite(r["env_steps_per_s"])
        assert set(res["goal"]["per_task"]) == set(tasks)

    def test_env_skips_past_the_wall_budget(self):
        res = main(
            ["env", "--quick", "--tasks", "cruise", "--budget", "0.2", "--max-minutes", "0.001"]
        )
        skipped = [r for r in res["results"] if r.get("skipped")]
        assert skipped and all("wall budget" in r["reason"] for r in skipped)
        assert all(_positive_finite(v) for _, v in _ratios(res["results"]) if v is not None)

    def test_inference_quick(self):
        res = main(["inference", "--quick", "--backbones", "gru,mlp,mamba2"])
        _check_common(res)
        rows = {r["backbone"]: r for r in res["results"]}
        assert rows["mlp"]["state_bytes"] == 0
        assert rows["gru"]["state_bytes"] == 64 * 4  # one layer, hidden 64, float32
        assert rows["gru"]["parameters"] > 0
        for r in res["results"]:  # the filter is part of the onboard step
            assert r["policy_plus_filter_ms"] > 0 and r["filter_ms"] > 0
        assert res["mamba2_scan_vs_step_ratio_L256"] > 0
        assert set(res["goal"]["met"]) == {f"cruise/{b}" for b in ("gru", "mlp", "mamba2")}

    @pytest.mark.slow
    def test_inference_exported(self):
        """The AOTInductor controller timed beside today's paths (a compile per row)."""
        res = main(["inference", "--quick", "--backbones", "mlp", "--exported", "--margin", "da"])
        (row,) = res["results"]
        assert res["margin"] == "da" and row["exported_note"] == "AOTInductor package"
        assert _positive_finite(row["exported_ms"]) and _positive_finite(row["ratio_exported"])
        assert set(res["goal"]["met_exported"]) == {"cruise/mlp"}

    def test_train_quick(self):
        pytest.importorskip("sb3_contrib")
        res = main(["train", "--quick"])
        _check_common(res)
        assert res["sb3"]["available"]
        impls = {(r["impl"], r["backbone"], r["setting"]) for r in res["results"]}
        assert {("ours", "gru", "matched"), ("ours", "lstm", "best")} <= impls
        assert ("sb3_loop", "lstm", "matched") in impls
        for r in res["results"]:
            assert _positive_finite(r["frames_per_s"]) and r["frames"] > 0
        sb3 = next(r for r in res["results"] if r["impl"] == "sb3_loop")
        lstm = next(r for r in res["results"] if r["impl"] == "ours" and r["backbone"] == "lstm")
        assert sb3["parameters"] == pytest.approx(lstm["parameters"], rel=0.02)  # matched nets
        assert {(r["task"], r["backbone"]) for r in res["ratios"]} == {
            ("cruise", "gru"),
            ("cruise", "lstm"),
        }
        for r in res["ratios"]:
            assert _positive_finite(r["ratio_matched"]) and _positive_finite(r["ratio_best"])

    def test_train_without_sb3(self):
        res = main(["train", "--quick", "--no-sb3", "--backbones", "gru"])
        assert res["ratios"] == [] and not res["sb3"]["available"]
        assert {r["setting"] for r in res["results"]} == {"matched", "best"}

    def test_scaling_quick(self, tmp_path):
        png = tmp_path / "scaling.png"
        res = main(["scaling", "--quick", "--plot", str(png)])
        _check_common(res)
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
        assert [r["batch"] for r in res["env_vs_batch"]] == [1, 8]
        assert [r["episode_len"] for r in res["env_vs_episode_len"]] == [5, 20]
        assert [r["rollout_len"] for r in res["train_vs_rollout_len"]] == [20, 40]
        assert [r["num_envs"] for r in res["train_vs_envs"]] == [2, 4]
        for key in ("env_vs_batch", "env_vs_episode_len"):
            assert all(_positive_finite(r["us_per_env_step"]) for r in res[key])
        for key in ("train_vs_rollout_len", "train_vs_envs"):
            assert all(_positive_finite(r["us_per_frame"]) for r in res[key])
        for key in res:
            for r in res[key] if isinstance(res[key], list) else []:
                assert r["peak_mem_mb"] >= 0

    def test_unknown_task_names_the_choices(self, capsys):
        with pytest.raises(SystemExit) as e:  # a config mistake: one line, status 2
            main(["env", "--quick", "--tasks", "nope"])
        assert e.value.code == 2 and "valid choices" in capsys.readouterr().err

    @pytest.mark.parametrize(
        "argv, says",
        [
            (["env", "--loop-envs", "0"], "--loop-envs must be >= 1, got 0"),
            (["margin", "--min-reps", "0"], "--min-reps must be >= 1, got 0"),
            (["env", "--batches", "32,0"], "--batches must be >= 1 each, got [0]"),
            (["margin", "--reuse", "0,5"], "--reuse must be >= 1 each, got [0]"),
            (["allocator", "--pairs", "0"], "--pairs must be >= 1, got 0"),
        ],
    )
    def test_a_count_below_one_is_refused_before_timing(self, capsys, argv, says):
        with pytest.raises(SystemExit) as e:  # was a ZeroDivisionError after the timing
            main([*argv, "--tasks", "cruise"])
        assert e.value.code == 2 and says in capsys.readouterr().err
