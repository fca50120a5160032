"""Tests of the pure-PyTorch Mamba2 block and its TorchRL recurrent-module wrapper."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.envs.transforms import BurnInTransform
from torchrl.envs.utils import check_env_specs
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module

from safe_metarl.bench import mamba2 as bench_mamba2
from safe_metarl.bench.mamba2 import benchmark_scan_vs_step
from safe_metarl.modules import mamba2 as mamba2_mod
from safe_metarl.modules import ssd as ssd_mod
from safe_metarl.modules.mamba2 import Mamba2Module
from safe_metarl.modules.ssd import Mamba2Block, ssd_chunked_scan

D_MODEL, D_STATE, HEADDIM, CHUNK = 16, 8, 8, 8  # nheads = 2 * 16 / 8 = 4


def _make_block(seed: int = 0, **kwargs) -> Mamba2Block:
    torch.manual_seed(seed)
    kw = {"d_state": D_STATE, "headdim": HEADDIM, "chunk_size": CHUNK, **kwargs}
    block = Mamba2Block(D_MODEL, **kw)
    with torch.no_grad():  # make decays and the D skip non-trivial
        block.A_log.copy_(torch.randn(block.nheads))
        block.dt_bias.copy_(torch.randn(block.nheads))
        block.D.copy_(torch.randn(block.nheads))
        block.norm.weight.add_(0.1 * torch.randn(block.d_inner))
    return block


def _reset_pattern(b: int = 3, L: int = 37) -> torch.Tensor:
    is_init = torch.zeros(b, L, dtype=torch.bool)  # (b, L)
    is_init[0, [0, 20]] = True  # reset at the first step, mid-chunk later
    is_init[1, [5, 6, 36]] = True  # consecutive resets, reset at the last step
    is_init[2, [8, 16]] = True  # resets on chunk boundaries
    return is_init


def _step_loop(block, x, conv, ssm, is_init=None):
    ys, convs, ssms = [], [], []
    for t in range(x.shape[1]):
        reset = None if is_init is None else is_init[:, t]
        y, conv, ssm = block.step(x[:, t], conv, ssm, reset)
        ys.append(y)
        convs.append(conv)
        ssms.append(ssm)
    return torch.stack(ys, 1), torch.stack(convs, 1), torch.stack(ssms, 1)


def _rand_states(block, b):
    conv = torch.randn(b, block.conv_dim, block.d_conv)  # (b, conv_dim, k)
    ssm = torch.randn(b, block.nheads, block.headdim, block.d_state)  # (b, h, p, n)
    return conv, ssm


class TestMamba2Block:
    @pytest.mark.parametrize("ngroups", [1, 2])
    @pytest.mark.parametrize("resets", ["mixed", "first", "none"])
    def test_step_equals_sequence(self, ngroups, resets):
        block = _make_block(ngroups=ngroups)
        b, L = 3, 37  # 37 is not a multiple of chunk_size = 8
        x = torch.randn(b, L, D_MODEL)
        conv0, ssm0 = _rand_states(block, b)
        if resets == "mixed":
            is_init = _reset_pattern(b, L)  # (b, L)
        elif resets == "first":  # only at step 0 (rows 0 and 2)
            is_init = torch.zeros(b, L, dtype=torch.bool)
            is_init[::2, 0] = True
        else:
            is_init = None
        with torch.no_grad():
            y_seq, conv_seq, ssm_seq = block.forward_sequence(x, conv0, ssm0, is_init)
            y_all, conv_all, ssm_all = block.forward_sequence(
                x, conv0, ssm0, is_init, return_all_states=True
            )
            y_step, conv_step, ssm_step = _step_loop(block, x, conv0, ssm0, is_init)
        tol = {"atol": 1e-5, "rtol": 1e-5}
        torch.testing.assert_close(y_seq, y_step, **tol)
        torch.testing.assert_close(conv_seq, conv_step[:, -1], **tol)
        torch.testing.assert_close(ssm_seq, ssm_step[:, -1], **tol)
        torch.testing.assert_close(y_all, y_step, **tol)
        torch.testing.assert_close(conv_all, conv_step, **tol)
        torch.testing.assert_close(ssm_all, ssm_step, **tol)

    def test_stored_state_and_resets(self):
        block = _make_block()
        b, L = 3, 37
        x = torch.randn(b, L, D_MODEL)
        conv0, ssm0 = _rand_states(block, b)
        is_init = _reset_pattern(b, L)
        with torch.no_grad():
            y, _, _ = block.forward_sequence(x, conv0, ssm0, is_init)
            y_zero, _, _ = block.forward_sequence(x, None, None, is_init)
            # the stored state matters where no reset happened yet ...
            assert not torch.allclose(y[1:, :5], y_zero[1:, :5], atol=1e-4)
            # ... and is ignored on rows that reset at step 0
            torch.testing.assert_close(y[0], y_zero[0], atol=1e-6, rtol=1e-6)
            # nothing before a reset (inputs, conv window, ssm state) leaks past it
            x2 = x.clone()
            x2[0, :20] = torch.randn(20, D_MODEL)
            x2[1, :6] = torch.randn(6, D_MODEL)
            x2[2, :16] = torch.randn(16, D_MODEL)
            conv2, ssm2 = _rand_states(block, b)
            y2, c2, s2 = block.forward_sequence(x2, conv2, ssm2, is_init)
            _, c1, s1 = block.forward_sequence(x, conv0, ssm0, is_init)
        for row, start in [(0, 20), (1, 6), (2, 16)]:
            torch.testing.assert_close(y2[row, start:], y[row, start:], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(c2, c1)
        torch.testing.assert_close(s2, s1, atol=1e-6, rtol=1e-6)

    @pytest.mark.parametrize("L", [1, 3, 8])
    def test_short_sequences(self, L):
        block = _make_block()
        x = torch.randn(2, L, D_MODEL)
        conv0, ssm0 = _rand_states(block, 2)
        is_init = torch.zeros(2, L, dtype=torch.bool)
        is_init[1, L // 2] = True
        with torch.no_grad():
            y, c, s = block.forward_sequence(x, conv0, ssm0, is_init)
            y_ref, c_ref, s_ref = _step_loop(block, x, conv0, ssm0, is_init)
        torch.testing.assert_close(y, y_ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(c, c_ref[:, -1], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(s, s_ref[:, -1], atol=1e-5, rtol=1e-5)

    def test_gradients_match_step_loop(self):
        block = _make_block()
        b, L = 3, 37
        x = torch.randn(b, L, D_MODEL)
        conv0, ssm0 = _rand_states(block, b)
        is_init = _reset_pattern(b, L)
        w_y = torch.randn(b, L, D_MODEL)
        w_c = torch.randn_like(conv0)
        w_s = torch.randn_like(ssm0)

        def grads(fn):
            inputs = [t.clone().requires_grad_(True) for t in (x, conv0, ssm0)]
            y, c, s = fn(*inputs)
            loss = (y * w_y).sum() + (c * w_c).sum() + (s * w_s).sum()
            params = list(block.parameters())
            return torch.autograd.grad(loss, inputs + params)

        g_seq = grads(lambda x_, c_, s_: block.forward_sequence(x_, c_, s_, is_init))

        def step_fn(x_, c_, s_):
            y, c, s = _step_loop(block, x_, c_, s_, is_init)
            return y, c[:, -1], s[:, -1]

        g_step = grads(step_fn)
        names = ["x", "conv_state", "ssm_state"] + [n for n, _ in block.named_parameters()]
        for name, a, r in zip(names, g_seq, g_step):
            assert torch.isfinite(a).all(), name
            rel = (a - r).norm() / r.norm().clamp_min(1e-12)
            assert rel < 1e-4, (name, rel.item())

    def test_gradients_finite_with_extreme_decays(self):
        block = _make_block()
        with torch.no_grad():
            block.A_log.fill_(5.0)  # A = -148
            block.dt_bias.fill_(8.0)  # dt ~ 8: log-decay ~ -1e3 per step
        x = torch.randn(2, 40, D_MODEL, requires_grad=True)
        conv0, ssm0 = _rand_states(block, 2)
        ssm0.requires_grad_(True)
        is_init = torch.zeros(2, 40, dtype=torch.bool)
        is_init[:, ::3] = True
        y, c, s = block.forward_sequence(x, conv0, ssm0, is_init, return_all_states=True)
        (y.square().sum() + s.square().sum() + c.square().sum()).backward()
        for t in [x.grad, ssm0.grad, *(p.grad for p in block.parameters())]:
            assert t is not None and torch.isfinite(t).all()

    def test_ssd_scan_matches_naive_recurrence(self):
        torch.manual_seed(1)
        b, L, h, p, n = 2, 13, 3, 4, 5
        X = torch.randn(b, L, h, p, dtype=torch.float64)
        a = -torch.rand(b, L, h, dtype=torch.float64) * 2
        B = torch.randn(b, L, h, n, dtype=torch.float64)
        C = torch.randn(b, L, h, n, dtype=torch.float64)
        h0 = torch.randn(b, h, p, n, dtype=torch.float64)
        resets = torch.zeros(b, L, dtype=torch.bool)
        resets[0, [0, 4, 9]] = True
        Y, hT, H = ssd_chunked_scan(
            X, a, B, C, 4, h0, resets.long().cumsum(1), return_all_states=True
        )
        state = h0
        for t in range(L):
            keep = (~resets[:, t]).double()[:, None, None, None]
            state = (
                state * keep * a[:, t].exp()[..., None, None]
                + X[:, t, ..., None] * B[:, t, :, None, :]
            )
            torch.testing.assert_close(H[:, t], state)
            torch.testing.assert_close(Y[:, t], torch.einsum("bhpn,bhn->bhp", state, C[:, t]))
        torch.testing.assert_close(hT, state)

    def test_benchmark_function(self):
        ratio = benchmark_scan_vs_step(L=32, batch=2, repeats=1, reset_every=7, num_threads=1)
        assert isinstance(ratio, float) and ratio > 0

    @pytest.mark.gpu
    @pytest.mark.skipif(
        not (torch.cuda.is_available() and ssd_mod._has_mamba_ssm),
        reason="needs CUDA and mamba_ssm",
    )
    def test_fast_path_matches_pure_path(self):
        block = _make_block().cuda()
        b, L = 4, 96
        x = torch.randn(b, L, D_MODEL, device="cuda")
        conv0 = torch.randn(b, block.conv_dim, block.d_conv, device="cuda")
        ssm0 = torch.randn(b, block.nheads, block.headdim, block.d_state, device="cuda")
        is_init = torch.zeros(b, L, dtype=torch.bool, device="cuda")
        is_init[0, 0] = True
        assert ssd_mod._load_mamba_kernel() is not None
        y_fast, c_fast, s_fast = block.forward_sequence(x, conv0, ssm0, is_init)
        block.use_fast_path = False
        y_pure, c_pure, s_pure = block.forward_sequence(x, conv0, ssm0, is_init)
        torch.testing.assert_close(y_fast, y_pure, atol=1e-3, rtol=1e-3)
        torch.testing.assert_close(c_fast, c_pure)
        torch.testing.assert_close(s_fast, s_pure, atol=1e-3, rtol=1e-3)


# ---------------------------------------------------------------------------------------
# TorchRL protocol
# ---------------------------------------------------------------------------------------
OBS_DIM, ACT_DIM = 5, 2
KEYS = {
    "in_keys": ["obs", "conv", "ssm"],
    "out_keys": ["embed", ("next", "conv"), ("next", "ssm")],
}


def _make_module(**kwargs) -> Mamba2Module:
    torch.manual_seed(0)
    kw = {
        "d_state": D_STATE,
        "headdim": HEADDIM,
        "chunk_size": CHUNK,
        "num_layers": 2,
        **KEYS,
        **kwargs,
    }
    module = Mamba2Module(OBS_DIM, D_MODEL, **kw)
    with torch.no_grad():
        for layer in module.layers:
            layer.A_log.copy_(torch.randn(layer.nheads))
            layer.dt_bias.copy_(torch.randn(layer.nheads))
    return module


class _ToyEnv(EnvBase):
    """A deterministic toy env whose episodes last ``horizon`` steps."""

    def __init__(self, horizon: int = 6):
        super().__init__(batch_size=torch.Size([]))
        self.horizon = horizon
        self.observation_spec = Composite(observation=Unbounded(shape=(OBS_DIM,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACT_DIM,))
        self.reward_spec = Unbounded(shape=(1,))

    def _reset(self, tensordict=None):
        self._t = 0
        self._obs = torch.randn(OBS_DIM)
        return TensorDict({"observation": self._obs.clone()}, batch_size=[])

    def _step(self, tensordict):
        self._t += 1
        action = tensordict["action"]
        self._obs = 0.9 * self._obs + 0.1 * action.sum() + 0.05 * torch.randn(OBS_DIM)
        done = torch.tensor([self._t >= self.horizon])
        return TensorDict(
            {
                "observation": self._obs.clone(),
                "reward": -self._obs.square().sum(-1, keepdim=True),
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=[],
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def _rollout_data(module, B=3, T=23, garbage_at_resets=True):
    """Step-mode rollout by hand; returns the stacked (B, T) data and outputs."""
    torch.manual_seed(3)
    obs = torch.randn(B, T, OBS_DIM)
    is_init = torch.zeros(B, T, 1, dtype=torch.bool)
    is_init[0, [0, min(9, T - 1)]] = True
    if B > 1:
        is_init[1, 8] = True  # on a chunk boundary
    if B > 2:
        is_init[2, [T // 2 + 1, T // 2 + 2]] = True  # consecutive resets
    conv = torch.randn(B, *module.conv_state_shape)
    ssm = torch.randn(B, *module.ssm_state_shape)
    steps = []
    with torch.no_grad():
        for t in range(T):
            if garbage_at_resets:  # a collector would store zeros here; must not matter
                reset = is_init[:, t, 0]
                conv = torch.where(reset[:, None, None, None], torch.randn_like(conv), conv)
                ssm = torch.where(reset[:, None, None, None, None], torch.randn_like(ssm), ssm)
            td = TensorDict(
                {"obs": obs[:, t], "is_init": is_init[:, t], "conv": conv, "ssm": ssm}, [B]
            )
            td = module(td)
            steps.append(td)
            conv, ssm = td["next", "conv"], td["next", "ssm"]
    return torch.stack(steps, 1)


class TestMamba2Module:
    def test_step_mode_matches_recurrent_mode(self):
        module = _make_module()
        data = _rollout_data(module)
        inputs = data.select("obs", "is_init", "conv", "ssm")
        assert not module.recurrent_mode
        with set_recurrent_mode(True):
            assert module.recurrent_mode
            out = module(inputs.clone())
        tol = {"atol": 1e-5, "rtol": 1e-5}
        torch.testing.assert_close(out["embed"], data["embed"], **tol)
        torch.testing.assert_close(out["next", "conv"], data["next", "conv"], **tol)
        torch.testing.assert_close(out["next", "ssm"], data["next", "ssm"], **tol)

    def test_next_state_layouts(self):
        module = _make_module(next_states="traj_end")
        data = _rollout_data(module)
        inputs = data.select("obs", "is_init", "conv", "ssm")
        with set_recurrent_mode(True):
            traj_end = module(inputs.clone())
        last_module = _make_module(next_states="last")
        with set_recurrent_mode(True):
            last = last_module(inputs.clone())
        is_init = data["is_init"].squeeze(-1)
        end = torch.cat([is_init[:, 1:], torch.ones_like(is_init[:, :1])], 1)
        for key in ("conv", "ssm"):
            ref = data["next", key]
            torch.testing.assert_close(traj_end["next", key][end], ref[end], atol=1e-5, rtol=1e-5)
            assert (traj_end["next", key][~end] == 0).all()
            torch.testing.assert_close(last["next", key][:, -1], ref[:, -1], atol=1e-5, rtol=1e-5)
            assert (last["next", key][:, :-1] == 0).all()
        torch.testing.assert_close(last["embed"], data["embed"], atol=1e-5, rtol=1e-5)

    def test_batch_shapes_and_modes(self):
        module = _make_module()
        data = _rollout_data(module, B=4, T=11)
        inputs = data.select("obs", "is_init", "conv", "ssm")
        # extra leading batch dims in recurrent mode: (2, 2, T)
        recurrent = module.set_recurrent_mode(True)
        assert recurrent.recurrent_mode and not module.recurrent_mode
        assert recurrent.layers[0].A_log is module.layers[0].A_log
        out = recurrent(inputs.clone().reshape(2, 2, 11))
        assert out.shape == (2, 2, 11)
        torch.testing.assert_close(
            out["embed"].reshape(4, 11, -1), data["embed"], atol=1e-5, rtol=1e-5
        )
        # a 1-d tensordict is a single sequence in recurrent mode
        seq = Mamba2Module(
            OBS_DIM,
            D_MODEL,
            d_state=D_STATE,
            headdim=HEADDIM,
            num_layers=2,
            default_recurrent_mode=True,
            **KEYS,
        )
        seq.load_state_dict(module.state_dict())
        out1 = seq(inputs[1].clone())
        torch.testing.assert_close(out1["embed"], data["embed"][1], atol=1e-5, rtol=1e-5)
        with set_recurrent_mode(False):  # the context manager overrides the default
            assert not seq.recurrent_mode
        # step mode on a (2, 2) batch of independent steps
        step_td = inputs[:, 3].clone().reshape(2, 2)
        out_step = module(step_td)
        assert out_step["next", "ssm"].shape == (2, 2, *module.ssm_state_shape)
        torch.testing.assert_close(
            out_step["embed"].reshape(4, -1), data["embed"][:, 3], atol=1e-5, rtol=1e-5
        )
        # missing states and is_init read as zeros / no reset
        bare = module(TensorDict({"obs": torch.randn(3, OBS_DIM)}, [3]))
        assert bare["next", "conv"].shape == (3, *module.conv_state_shape)
        with pytest.raises(RuntimeError):
            module.recurrent_mode = True

    def test_primer_and_sequential(self):
        module = _make_module()
        primer = module.make_tensordict_primer()
        assert primer.primers["conv"].shape == module.conv_state_shape
        assert primer.primers["ssm"].shape == module.ssm_state_shape
        blk = module.layers[0]
        assert module.conv_state_shape == (2, blk.conv_dim, blk.d_conv)
        assert module.ssm_state_shape == (2, blk.nheads, blk.headdim, blk.d_state)
        head = TensorDictModule(torch.nn.Linear(D_MODEL, ACT_DIM), ["embed"], ["action"])
        policy = TensorDictSequential(module, head)
        primers = get_primers_from_module(policy)
        assert set(primers.primers.keys()) == {"conv", "ssm"}
        bad = Mamba2Module(
            OBS_DIM,
            D_MODEL,
            d_state=D_STATE,
            headdim=HEADDIM,
            in_keys=["obs", "c", "s"],
            out_keys=["embed", ("next", "x"), ("next", "s")],
        )
        with pytest.raises(RuntimeError):
            bad.make_tensordict_primer()

    def test_env_rollout_and_replay(self):
        module = _make_module(in_keys=["observation", "conv", "ssm"])
        head = TensorDictModule(
            torch.nn.Sequential(torch.nn.Linear(D_MODEL, ACT_DIM), torch.nn.Tanh()),
            ["embed"],
            ["action"],
        )
        policy = TensorDictSequential(module, head)
        env = TransformedEnv(_ToyEnv(horizon=6), InitTracker())
        env.append_transform(module.make_tensordict_primer())
        check_env_specs(env, seed=0)
        with torch.no_grad():
            rollout = env.rollout(20, policy, break_when_any_done=False)
        assert rollout.shape == (20,)
        assert rollout["is_init"].sum() == 4  # steps 0, 6, 12, 18
        replay = rollout.select("observation", "is_init", "conv", "ssm").clone()
        with torch.no_grad(), set_recurrent_mode(True):
            replay = policy(replay)
        torch.testing.assert_close(replay["embed"], rollout["embed"], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(replay["action"], rollout["action"], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(
            replay["next", "ssm"], rollout["next", "ssm"], atol=1e-5, rtol=1e-5
        )

    def test_burn_in_transform(self):
        module = _make_module(default_recurrent_mode=True)
        data = _rollout_data(module.set_recurrent_mode(False), B=2, T=12)
        inputs = data.select("obs", "is_init", "conv", "ssm")
        burn = BurnInTransform(modules=[module], burn_in=5)
        out = burn(inputs.clone())
        assert out.shape == (2, 7)
        torch.testing.assert_close(
            out["ssm"][:, 0], data["next", "ssm"][:, 4], atol=1e-5, rtol=1e-5
        )
        torch.testing.assert_close(
            out["conv"][:, 0], data["next", "conv"][:, 4], atol=1e-5, rtol=1e-5
        )

    def test_gradients_through_module(self):
        module = _make_module()
        data = _rollout_data(module, B=2, T=10)
        inputs = data.select("obs", "is_init", "conv", "ssm")
        with set_recurrent_mode(True):
            out = module(inputs.clone())
        out["embed"].square().mean().backward()
        for name, p in module.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name


class TestMamba2Docs:
    def test_docstring_examples(self):
        import doctest

        for mod in (ssd_mod, mamba2_mod, bench_mamba2):
            result = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE)
            assert result.attempted > 0 and result.failed == 0, mod.__name__
