"""Paired comparison with the fixed gains (``vs_fixed_*`` of ``eval.json``)."""

import math

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos.common import make_base_env, make_filter
from safe_metarl.evaluation.paired import format_paired, paired_vs_fixed
from safe_metarl.evaluation.rollout import FixedGainPolicy, run_bank


def _cfg():
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(
            config_name="config",
            overrides=["task=cruise", "eval.episodes=24", "task.settings.horizon=60"],
        )


def test_paired_difference_uses_the_same_cases_and_noise():
    cfg = _cfg()
    codec = make_filter(make_base_env(cfg.task, 1, 0).system, cfg.task, cfg.filter).codec
    fixed = codec.encode([[1.0, 1.0, 0.1]], 0.03)
    other = codec.encode([[1.0, 1.0, 0.1]], 0.01)
    _, same, _ = run_bank(cfg, FixedGainPolicy(fixed), progress=False)
    out = paired_vs_fixed(cfg, same)
    # the baseline itself: zero difference on every case (common random numbers)
    assert out["vs_fixed_fuel_diff_mean"] == 0.0 and out["vs_fixed_fuel_diff_se"] == 0.0
    assert out["vs_fixed_less_fuel_rate"] == 0.0
    assert out["vs_fixed_fuel_mean"] == pytest.approx(float(same["fuel"].double().mean()))
    _, per, _ = run_bank(cfg, FixedGainPolicy(other), progress=False)
    out = paired_vs_fixed(cfg, per)
    d = (per["fuel"] - same["fuel"]).double()
    assert out["vs_fixed_fuel_diff_mean"] == pytest.approx(float(d.mean()))
    assert out["vs_fixed_fuel_diff_se"] == pytest.approx(float(d.std()) / math.sqrt(24))
    assert out["vs_fixed_less_fuel_rate"] == pytest.approx(float((d < 0).double().mean()))
    # a lower CLF gain spends less on tracking: less fuel on most cases
    assert out["vs_fixed_fuel_diff_mean"] < 0 and out["vs_fixed_less_fuel_rate"] > 0.5
    line = format_paired({**out, "fuel_unit": "g0*s"})
    assert "paired s.e." in line and "g0*s" in line
    assert torch.isfinite(per["fuel"]).all()


def test_fixed_cache_reuses_the_baseline_and_keys_on_what_it_reads(tmp_path, monkeypatch):
    from omegaconf import open_dict

    import safe_metarl.evaluation.paired as paired

    cfg = _cfg()
    with open_dict(cfg):
        cfg.eval.fixed_cache = str(tmp_path)
    codec = make_filter(make_base_env(cfg.task, 1, 0).system, cfg.task, cfg.filter).codec
    _, per, _ = run_bank(
        cfg, FixedGainPolicy(codec.encode([[1.0, 1.0, 0.1]], 0.01)), progress=False
    )
    first = paired_vs_fixed(cfg, per)
    assert first["vs_fixed_cache"]["hit"] is False
    assert len(list(tmp_path.glob("cruise-*.pt"))) == 1
    calls = []
    monkeypatch.setattr(paired, "run_bank", lambda *a, **k: calls.append(1) or run_bank(*a, **k))
    again = paired_vs_fixed(cfg, per)
    assert again["vs_fixed_cache"]["hit"] is True and calls == []
    assert {k: v for k, v in again.items() if k != "vs_fixed_cache"} == {
        k: v for k, v in first.items() if k != "vs_fixed_cache"
    }
    # anything the baseline reads changes the key: the gains, the filter, the bank
    key = paired.fixed_cache_key(cfg)
    for node, name, value in [
        ("task", "fixed_gains", {"theta": [[1.0, 1.0, 0.5]], "cv": 0.03}),
        ("filter", "margin", "none"),
        ("eval", "bank_seed", 7),
    ]:
        other = cfg.copy()
        with open_dict(other):
            other[node][name] = value
        assert paired.fixed_cache_key(other) != key, (node, name)
    # a cache of another bank's size is not used (recomputed, then overwritten)
    bad = tmp_path / next(tmp_path.glob("cruise-*.pt")).name
    torch.save({"fuel": torch.zeros(3), "safe": torch.zeros(3)}, bad)
    third = paired_vs_fixed(cfg, per)
    assert third["vs_fixed_cache"]["hit"] is False and calls == [1]
    assert third["vs_fixed_fuel_mean"] == first["vs_fixed_fuel_mean"]
    # a truncated file, and one holding another key, are recomputed too
    bad.write_bytes(bad.read_bytes()[:40])
    assert paired_vs_fixed(cfg, per)["vs_fixed_cache"]["hit"] is False and calls == [1, 1]
    blob = torch.load(bad, weights_only=True)
    torch.save({**blob, "key": "0" * 20}, bad)
    assert paired_vs_fixed(cfg, per)["vs_fixed_cache"]["hit"] is False and len(calls) == 3
    assert paired_vs_fixed(cfg, per)["vs_fixed_cache"]["hit"] is True and len(calls) == 3
