"""The sequence helpers both algorithms share: windows across batches, burn-in."""

import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import GRUModule, set_recurrent_mode

from safe_metarl.algos.sequences import SequenceWindows, split_burn_in, zero_first_states


def _saved(obj):
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    return buf


def _stream(n_env=2, T=6, start=0):
    t = torch.arange(start, start + T, dtype=torch.float32).expand(n_env, T)
    return TensorDict(
        {"t": t.unsqueeze(-1).clone(), "is_init": torch.zeros(n_env, T, 1, dtype=torch.bool)},
        [n_env, T],
    )


class TestSequenceWindows:
    @pytest.mark.parametrize("length, stride, T", [(5, 3, 6), (7, 3, 4), (4, 4, 8), (3, 1, 5)])
    def test_windows_cover_the_stream_in_order_across_batches(self, length, stride, T):
        w = SequenceWindows(length, stride)
        got = []
        for b in range(4):
            out = w(_stream(T=T, start=b * T))
            if out is not None:
                got.append(out["t"][..., 0].reshape(2, -1, length))
        windows = torch.cat(got, 1)[0]  # env 0: (n, length)
        n = windows.shape[0]
        assert n == (4 * T - length) // stride + 1
        expected = torch.arange(n).unsqueeze(1) * stride + torch.arange(length)
        assert torch.equal(windows, expected.float())
        # the tail is exactly what the next window still needs
        if n * stride == 4 * T:
            assert w.tail is None
        else:
            assert torch.equal(w.tail["t"][0, :, 0], torch.arange(n * stride, 4 * T).float())

    @pytest.mark.parametrize("length, stride, T", [(7, 3, 4), (9, 2, 5), (5, 3, 6)])
    def test_checkpointed_tail_keeps_the_states_at_window_starts(self, length, stride, T):
        w = SequenceWindows(length, stride)
        w(_stream(T=T))
        w.tail.set("rs", torch.randn(*w.tail.shape, 3, 2))
        steps = w.tail.shape[1]
        sd = w.state_dict(sparse=("rs", "absent"))
        ((key, starts),) = sd["starts"]
        assert key == "rs" and starts.shape[1] == len(range(0, steps, stride))
        back = SequenceWindows(length, stride)
        back.load_state_dict(torch.load(_saved(sd), weights_only=False))
        assert torch.equal(back.tail["t"], w.tail["t"])
        mask = torch.zeros(steps, dtype=torch.bool)
        mask[::stride] = True
        assert torch.equal(back.tail["rs"][:, mask], w.tail["rs"][:, mask])
        assert not back.tail["rs"][:, ~mask].any()
        # every window the next batch completes starts at a kept step with the same state
        nxt = _stream(T=T, start=T)
        nxt.set("rs", torch.randn(*nxt.shape, 3, 2))
        a, b = w(nxt.clone()), back(nxt.clone())
        assert torch.equal(a["rs"][:, 0], b["rs"][:, 0]) and torch.equal(a["t"], b["t"])

    def test_checkpointed_tail_reads_the_dense_format_and_none(self):
        w = SequenceWindows(5, 3)
        assert w.state_dict(sparse=("t",)) is None
        w(_stream(T=6))
        back = SequenceWindows(5, 3)
        back.load_state_dict(w.tail.to_dict())  # what checkpoints kept before
        assert torch.equal(back.tail["t"], w.tail["t"])
        back.load_state_dict(None)
        assert back.tail is None

    def test_checkpointed_tail_of_another_stride_is_refused(self):
        """A context saved with one stride cannot be read with another: its states sit
        at other steps (also for a checkpoint that does not record its stride)."""
        w = SequenceWindows(9, 2)
        w(_stream(T=5))
        w.tail.set("rs", torch.randn(*w.tail.shape, 3))
        sd = w.state_dict(sparse=("rs",))
        assert sd["stride"] == 2
        with pytest.raises(ValueError, match=r"every 2 steps.*start every 3"):
            SequenceWindows(9, 3).load_state_dict(sd)
        old = {k: v for k, v in sd.items() if k != "stride"}  # session 22's format
        with pytest.raises(ValueError, match="start every 3"):
            SequenceWindows(9, 3).load_state_dict(old)
        back = SequenceWindows(9, 2)
        back.load_state_dict(old)
        assert torch.equal(back.tail["t"], w.tail["t"])

    def test_first_batch_padded_with_a_context_of_resets(self):
        K, L = 2, 3
        w = SequenceWindows(K + L, L, pad_first=True)
        out = w(_stream(T=6))
        assert out.shape == (2 * 2, K + L)  # every step of the batch is a loss step once
        assert out["t"][0, :, 0].tolist() == [0, 0, 0, 1, 2]
        assert out["is_init"][0, :, 0].tolist() == [True, True, False, False, False]
        assert out["t"][1, :, 0].tolist() == [1, 2, 3, 4, 5]
        assert w.tail["t"][0, :, 0].tolist() == [4, 5]
        out = w(_stream(T=6, start=6))  # the next batch continues from the tail, unpadded
        assert out["t"][0, :, 0].tolist() == [4, 5, 6, 7, 8]
        assert not out["is_init"].any()

    def test_no_tail_without_burn_in(self):
        w = SequenceWindows(3, 3, pad_first=True)
        assert w(_stream(T=6)).shape == (4, 3)
        assert w.tail is None

    def test_bad_stride_names_the_values(self):
        with pytest.raises(ValueError, match="stride=4, length=3"):
            SequenceWindows(3, 4)


def _gru_td(B=3, S=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "x": torch.randn(B, S, 2, generator=g),
            "rs_h": torch.randn(B, S, 1, 4, generator=g),
            "is_init": torch.zeros(B, S, 1, dtype=torch.bool),
        },
        [B, S],
    )


class TestSplitBurnIn:
    def _gru(self):
        torch.manual_seed(0)
        return GRUModule(
            input_size=2,
            hidden_size=4,
            in_keys=["x", "rs_h", "is_init"],
            out_keys=["y", ("next", "rs_h")],
        )

    def test_state_after_burn_in_is_the_step_by_step_state(self):
        gru, K = self._gru(), 3
        td = _gru_td()
        zero_first_states(td, ["rs_h"])
        with set_recurrent_mode(True):
            warm, rest = split_burn_in(td.clone(), K, [gru], ["rs_h"])
        assert rest.shape == (3, 4) and warm.shape == (3, K)
        # step by step from a zero state over the K burn-in steps
        h = torch.zeros(3, 1, 4)
        for t in range(K):
            step = TensorDict({"x": td["x"][:, t], "rs_h": h, "is_init": td["is_init"][:, t]}, [3])
            h = gru(step)["next", "rs_h"]
        torch.testing.assert_close(rest["rs_h"][:, 0], h)
        # the later stored states are kept (a recurrent module reads only the first)
        torch.testing.assert_close(rest["rs_h"][:, 1:], td["rs_h"][:, K + 1 :])
        assert not warm["y"].requires_grad

    def test_state_zeroed_where_the_first_loss_step_starts_an_episode(self):
        gru, K = self._gru(), 3
        td = _gru_td()
        td["is_init"][:, K] = torch.tensor([True, False, True]).unsqueeze(-1)
        with set_recurrent_mode(True):
            _, rest = split_burn_in(td, K, [gru], ["rs_h"])
        first = rest["rs_h"][:, 0].reshape(3, -1)
        assert torch.all(first[0] == 0) and torch.all(first[2] == 0)
        assert first[1].abs().sum() > 0

    def test_missing_states_start_from_zero_pads(self):
        gru, K = self._gru(), 2
        td = _gru_td().exclude("rs_h")
        with set_recurrent_mode(True):
            _, rest = split_burn_in(td, K, [gru], ["rs_h"])
        assert rest["rs_h"][:, 0].abs().sum() > 0
        assert torch.all(rest["rs_h"][:, 1:] == 0)

    def test_too_short_sequences_are_refused(self):
        with pytest.raises(ValueError, match="burn_in=7 needs sequences longer than 7"):
            split_burn_in(_gru_td(S=7), 7, [self._gru()], ["rs_h"])


def test_docstring_examples():
    import doctest

    from safe_metarl.algos import sequences

    result = doctest.testmod(sequences, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
