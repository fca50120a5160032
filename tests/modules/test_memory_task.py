"""A backbone can learn to remember: recall a value shown only at the first step.

Each sequence shows a random sign ``c`` at ``t = 0`` and zeros afterwards; the target at the
last step is ``c``. Recurrent backbones solve it; the memoryless MLP cannot (its last input
is always zero, so it can do no better than chance).
"""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import set_recurrent_mode

from safe_metarl.modules.backbones import make_backbone

T = 12


def _batch(n, gen):
    c = torch.randint(0, 2, (n,), generator=gen).float() * 2 - 1
    obs = torch.zeros(n, T, 2)
    obs[:, 0, 0] = c
    obs[:, :, 1] = torch.linspace(0, 1, T)  # a clock, so the MLP knows where it is
    is_init = torch.zeros(n, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return obs, is_init, c


def _train(name, steps=250, seed=0):
    torch.manual_seed(seed)
    kw = {"d_state": 8, "headdim": 8, "chunk_size": 8} if name == "mamba2" else {}
    bb = make_backbone(name, 2, 16, "observation", "feat", "rs", **kw)
    net = TensorDictSequential(bb, TensorDictModule(nn.Linear(16, 1), ["feat"], ["y"]))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(seed)
    state_keys = [k[1] for k in bb.out_keys if isinstance(k, tuple) and k[0] == "next"]
    shapes = {}
    if state_keys:
        primer = bb.make_tensordict_primer().primers
        shapes = {k: primer[k].shape for k in state_keys}

    def run(n):
        obs, is_init, c = _batch(n, gen)
        td = TensorDict(
            {
                "observation": obs,
                "is_init": is_init,
                **{k: torch.zeros(n, T, *s) for k, s in shapes.items()},
            },
            [n, T],
        )
        with set_recurrent_mode(True):
            y = net(td)["y"][:, -1, 0]
        return y, c

    for _ in range(steps):
        y, c = run(64)
        loss = ((y - c) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        y, c = run(512)
    return (torch.sign(y) == c).float().mean().item()


@pytest.mark.slow
class TestMemoryTask:
    @pytest.mark.parametrize("name", ["gru", "lstm", "mamba2"])
    def test_recurrent_backbones_remember(self, name):
        assert _train(name) > 0.95

    def test_mlp_cannot(self):
        assert _train("mlp") < 0.65
