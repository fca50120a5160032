"""The update's GEMM floor (`bench train`): FLOPs and shapes against hand counts."""

import math

import pytest
import torch

from safe_metarl.bench import main
from safe_metarl.bench.floor import GemmRecorder, gemm_seconds

T, B, N_IN, H = 7, 5, 3, 16


@pytest.mark.parametrize(("cls", "gates"), [(torch.nn.LSTM, 4), (torch.nn.GRU, 3)])
def test_recurrent_layer_flops_and_shapes(cls, gates):
    torch.manual_seed(0)
    layer = cls(N_IN, H, batch_first=True)
    x = torch.randn(B, T, N_IN)
    rec = GemmRecorder()
    with torch.no_grad(), rec:
        layer(x)
    assert rec.flops == 2 * T * B * gates * H * (N_IN + H)  # input projection + recurrence
    # the products are the input projection over all steps and the recurrent ones
    assert rec.shapes[("mm", 1, T * B, N_IN, gates * H, torch.float32)] == 1
    recurrent = [(s, c) for s, c in rec.shapes.items() if s[3] == H]
    assert sum(c * 2 * s[2] * s[3] * s[4] for s, c in recurrent) == 2 * T * B * gates * H * H
    # backward: the weights' gradients and the hidden state's, about twice the forward
    rec = GemmRecorder()
    with rec:
        y, _ = layer(x)
        y.sum().backward()
    fwd = 2 * T * B * gates * H * (N_IN + H)
    assert 2.4 * fwd <= rec.flops <= 3.0 * fwd


def test_linear_and_batched_products():
    rec = GemmRecorder()
    a, b = torch.randn(4, 6, 8), torch.randn(4, 8, 3)
    with rec:
        torch.nn.functional.linear(torch.randn(B, N_IN), torch.randn(H, N_IN), torch.randn(H))
        torch.bmm(a, b)
    assert rec.flops == 2 * B * N_IN * H + 2 * 4 * 6 * 8 * 3
    assert rec.shapes[("mm", 1, B, N_IN, H, torch.float32)] == 1
    assert rec.shapes[("bmm", 4, 6, 8, 3, torch.float32)] == 1


def test_gemm_seconds_is_a_time():
    s = gemm_seconds("mm", 1, 64, 64, 64, torch.float32, min_time=0.001)
    assert 0 < s < 1


def test_train_reports_the_floor_and_refuses_unknown_variants():
    res = main(["train", "--quick", "--no-sb3", "--backbones", "gru"])
    fl = res["floor"]
    assert {r["backbone"] for r in fl["results"]} == {"gru", "lstm"}
    for r in fl["results"]:
        assert r["update_flops"] > 0 and r["floor_s"] > 0 and r["update_s"] > 0
        assert math.isfinite(r["ratio"]) and r["ratio"] > 0
        assert r["flops_per_frame_epoch"] == pytest.approx(
            r["update_flops"] / (r["rollout_frames"] * r["epochs"])
        )
    assert fl["peak_gflops"] > 0
    with pytest.raises(SystemExit, match="valid choices"):
        main(["train", "--quick", "--no-sb3", "--variants", "fused"])
