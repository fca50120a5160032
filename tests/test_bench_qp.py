"""``bench qp --quick`` keeps working; its figures are not asserted (never a speed)."""

import json
import math

from safe_metarl.bench import main


def test_qp_quick():
    res = main(["qp", "--quick"])
    json.dumps(res)
    rows = res["results"]
    assert {(r["regime"], r["backend"]) for r in rows} == {
        (g, b) for g in ("fixed_gains", "random_gains") for b in ("enumerate", "batched")
    }
    for r in rows:
        assert r["qp_ms"] > 0 and r["env_steps_per_s"] > 0
    batched = [r for r in rows if r["backend"] == "batched"]
    assert all("mean_trivial" in r for r in batched)
    for r in res["ratios"]:
        assert math.isfinite(r["ratio_qp"]) and r["ratio_qp"] > 0
        assert math.isfinite(r["ratio_env"]) and r["ratio_env"] > 0
        # the two backends solve the recorded QPs alike
        assert r["status_mismatches"] == 0 and r["max_scaled_du"] <= 1e-9
