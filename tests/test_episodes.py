"""Each case's results beside `eval.json` (`eval_episodes.npz`) and the case-by-case
comparison of two evaluations (`tools/paired.py`)."""

import json

import numpy as np
import pytest
import torch

from safe_metarl.evaluation.episodes import compare, load_episodes, save_episodes
from safe_metarl.evaluation.paired import _save_atomic
from tests.tools_loader import load_tool


class Bank:  # the two attributes of an EvalBank that save_episodes and bank_digest read
    def __init__(self, n, seed=7, shift=0.0):
        self.seed = seed
        self.x0 = torch.arange(n * 2, dtype=torch.float64).reshape(n, 2) + shift
        self.params = {"m": torch.ones(n, dtype=torch.float64)}

    def __len__(self):
        return len(self.x0)


def per(fuel, safe, completion=None):
    out = {"fuel": torch.tensor(fuel, dtype=torch.float64), "safe": torch.tensor(safe)}
    if completion is not None:
        out["completion"] = torch.tensor(completion, dtype=torch.float64)
    return out


def test_roundtrip_keeps_every_value_and_the_bank(tmp_path):
    p = per([1.0, 2.5, 1 / 3], [True, False, True], [1.0, 0.25, 0.5])
    save_episodes(tmp_path / "eval_episodes.npz", p, Bank(3), {"task": "cruise"})
    got, meta = load_episodes(tmp_path)  # the folder
    assert set(got) == {"fuel", "safe", "completion"}
    for k, v in p.items():
        assert np.array_equal(got[k], v.numpy())  # exact, not rounded
    assert meta["task"] == "cruise" and meta["episodes"] == 3 and meta["bank_seed"] == 7
    assert len(meta["bank_digest"]) == 64
    assert not list(tmp_path.glob(".*tmp*"))  # written through a temporary file, renamed
    with pytest.raises(ValueError, match="expected"):
        save_episodes(tmp_path / "x.npz", per([1.0, 2.0], [True, True]), Bank(3), {})


def test_compare_is_case_by_case_and_refuses_another_bank(tmp_path):
    a = per([1.0, 2.0, 4.0, 3.0], [True, True, False, True], [1.0, 1.0, 0.2, 0.5])
    b = per([2.0, 2.0, 1.0, 5.0], [True, False, False, True], [1.0, 0.5, 0.2, 1.0])
    save_episodes(tmp_path / "a.npz", a, Bank(4), {})
    save_episodes(tmp_path / "b.npz", b, Bank(4), {})
    res = compare(load_episodes(tmp_path / "a.npz"), load_episodes(tmp_path / "b.npz"))
    d = np.array([-1.0, 0.0, 3.0, -2.0])
    assert res["bank_checked"] and res["cases"] == 4
    assert (res["safe_both"], res["safe_a_only"], res["safe_b_only"], res["safe_neither"]) == (
        2, 1, 0, 1,
    )  # fmt: skip
    assert res["fuel_diff_mean"] == pytest.approx(d.mean())
    assert res["fuel_diff_se"] == pytest.approx(d.std(ddof=1) / 2)
    assert res["fuel_a_lower_rate"] == 0.5
    assert res["fuel_diff_mean_safe_both"] == pytest.approx(-1.5)  # cases 0 and 3
    assert res["completion_diff_mean"] == pytest.approx(np.mean([0.0, 0.5, 0.0, -0.5]))
    save_episodes(tmp_path / "c.npz", b, Bank(4, shift=1.0), {})  # other initial states
    with pytest.raises(ValueError, match="digests"):
        compare(load_episodes(tmp_path / "a.npz"), load_episodes(tmp_path / "c.npz"))
    save_episodes(tmp_path / "d.npz", per([1.0], [True]), Bank(1), {})
    with pytest.raises(ValueError, match="cases"):
        compare(load_episodes(tmp_path / "a.npz"), load_episodes(tmp_path / "d.npz"))


def test_the_tool_pairs_a_run_with_a_fixed_cache_file(tmp_path, capsys):
    paired = load_tool("paired")
    a = per([1.0, 2.0, 4.0], [True, True, False])
    save_episodes(tmp_path / "eval_episodes.npz", a, Bank(3), {})
    cache = tmp_path / "cruise-0123456789abcdef0123.pt"  # as eval.fixed_cache writes it
    _save_atomic(cache, {k: v for k, v in per([2.0, 2.0, 2.0], [True, True, True]).items()})
    res = paired.main([str(tmp_path), str(cache), "--json", str(tmp_path / "out.json")])
    out = capsys.readouterr().out
    assert "NOT checked" in out and not res["bank_checked"]  # a cache file has no digest
    assert res["fuel_diff_mean"] == pytest.approx(1.0 / 3)
    assert json.loads((tmp_path / "out.json").read_text())["safe_b_only"] == 1
    with pytest.raises(SystemExit):
        paired.main([str(tmp_path), str(tmp_path / "missing")])
    assert "no eval_episodes.npz" in capsys.readouterr().err
