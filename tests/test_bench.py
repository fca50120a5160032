"""The benchmarks keep working (``--quick``); their figures are not asserted here."""

from safe_metarl.bench import main


class TestBench:
    def test_filter_quick(self, capsys):
        res = main(["filter", "--quick", "--backends", "clarabel"])
        assert res["per_env_loop_steps_per_s"] > 0
        assert {r["batch"] for r in res["results"]} == {1, 8}
        assert all(r["ratio"] > 0 for r in res["results"])

    def test_inference_quick(self):
        res = main(["inference", "--quick", "--backbones", "gru,mlp,mamba2"])
        rows = {r["backbone"]: r for r in res["results"]}
        assert rows["mlp"]["state_bytes"] == 0
        assert rows["gru"]["state_bytes"] == 64 * 4  # one layer, hidden 64, float32
        assert rows["gru"]["parameters"] > 0
        assert res["mamba2_scan_vs_step_ratio_L256"] > 0
