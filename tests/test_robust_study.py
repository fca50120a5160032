"""`tools/robust_study.py`: rows written as they end, rows chosen, and its `da` row stored
as the study's fixed-gain baseline (read by `paired_vs_fixed` without a rerun)."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

import safe_metarl.evaluation.paired as paired
from safe_metarl.evaluation.rollout import fixed_policy, run_bank

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("robust_study", ROOT / "tools/robust_study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_rows_merge_as_they_end_and_the_da_row_is_the_studys_baseline(study, tmp_path, monkeypatch):
    monkeypatch.setattr(study, "PARTIAL", tmp_path / "partial")
    out, cache = tmp_path / "cruise.json", tmp_path / "cache"
    study.run("cruise", 4, 2026, None, rows=["da"], out=out, fixed_cache=cache)
    study.run("cruise", 4, 2026, None, rows=["none"], out=out, fixed_cache=cache)
    d = json.loads(out.read_text())
    assert list(d["rows"]) == ["none", "da"]  # in the study's order, not the run order
    assert d["task"] == "cruise" and d["episodes"] == 4 and d["bank_seed"] == 2026
    assert len(list(cache.glob("cruise-*.pt"))) == 1  # the da row only
    assert not list((tmp_path / "partial").glob("*.pt"))  # progress files removed at the end

    # a training run's baseline of the same task, filter and bank reads it: no rerun
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(
            config_name="config",
            overrides=["task=cruise", "eval.episodes=4", f"eval.fixed_cache={cache}"],
        )
    torch.set_num_threads(1)  # the key holds the threads (the tool runs on one)
    _, per, _ = run_bank(cfg, fixed_policy(cfg), progress=False)
    calls = []
    monkeypatch.setattr(paired, "run_bank", lambda *a, **k: calls.append(1) or run_bank(*a, **k))
    res = paired.paired_vs_fixed(cfg, per)
    assert res["vs_fixed_cache"]["hit"] is True and calls == []
    assert res["vs_fixed_fuel_mean"] == pytest.approx(d["rows"]["da"]["fuel_mean"], rel=1e-12)
    assert res["vs_fixed_fuel_diff_mean"] == 0.0  # the same cases, noise and gains

    # without --rows, rows already in the file are kept, not rerun
    ran = []
    monkeypatch.setattr(study, "bank_row", lambda cfg, *a, **k: ran.append(cfg) or {"x": 1})
    res = study.run("cruise", 4, 2026, None, out=out, fixed_cache=cache)
    assert len(ran) == 3 and list(res["rows"]) == ["none", "da", "robust 1", "robust 2", "robust 3"]
    assert [c.filter.robust for c in ran] == [1.0, 2.0, 3.0]
    assert json.loads(out.read_text())["rows"]["none"] == d["rows"]["none"]


def test_bad_rows_and_another_studys_file_are_refused(study, tmp_path):
    with pytest.raises(SystemExit, match="unknown"):
        study.run("cruise", 4, 2026, None, rows=["robust 9"], out=tmp_path / "a.json")
    (tmp_path / "b.json").write_text(json.dumps({"task": "docking", "rows": {}}))
    with pytest.raises(SystemExit, match="another study"):
        study.run("cruise", 4, 2026, None, rows=["none"], out=tmp_path / "b.json")


def test_the_docs_table_replaces_only_its_own_block(study, tmp_path):
    row = {"safe_rate": 0.5, "h_safe_rate_continuous": 1.0, "qp_failure_rate": 0.5,
           "fuel_mean": 1.234, "violation_steps_total": 0, "dense_violation_steps": None}  # fmt: skip
    for task in ("inspection_adversarial", "cruise"):
        (tmp_path / f"{task}.json").write_text(
            json.dumps({"task": task, "episodes": 4, "rows": {"none": row, "da": row}})
        )
    (tmp_path / "notes.json").write_text("{}")  # no rows: not a study file, left out
    text = study.table(tmp_path)
    body = text.split("\n")[2:]
    assert [line.split(" | ")[0:2] for line in body] == [
        ["| cruise (4)", "none"], ["| cruise (4)", "da"],
        ["| inspection_adversarial (4)", "none"], ["| inspection_adversarial (4)", "da"],
    ]  # fmt: skip
    assert body[0].endswith("| 50.0 % | 100.0 % | 50.0 % | 1.23 | 0 / -- |")
    page = tmp_path / "page.md"
    page.write_text(f"intro\n\n{study.TABLE_MARK}\n| old |\n|---|\n| row |\n\nafter\n")
    study.write_table(page, text)
    assert page.read_text() == f"intro\n\n{study.TABLE_MARK}\n{text}\n\nafter\n"
    study.write_table(page, text)  # twice: the same page
    assert page.read_text() == f"intro\n\n{study.TABLE_MARK}\n{text}\n\nafter\n"
    (tmp_path / "other.md").write_text("no mark\n")
    with pytest.raises(SystemExit, match="no line"):
        study.write_table(tmp_path / "other.md", text)
