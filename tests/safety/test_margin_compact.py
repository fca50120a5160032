"""The time-sampled margin on compact DA coefficients equals the dense expansion to the
last bit, on the states the filtered envs of every task reach (the margin's default)."""

import dataclasses

import pytest
import torch

from safe_metarl.algos.common import fixed_gain_action, make_env
from safe_metarl.bench.common import compose_cfg
from safe_metarl.envs.registry import task_names
from safe_metarl.safety import margin as margin_mod
from safe_metarl.safety.margin import TimeSampledMargin, Uncertainty


def _flat(r, pre=""):
    if isinstance(r, torch.Tensor):
        return {pre: r}
    out = {}
    if isinstance(r, list | tuple):
        for i, v in enumerate(r):
            out.update(_flat(v, f"{pre}[{i}]"))
    elif dataclasses.is_dataclass(r):
        for f in dataclasses.fields(r):
            out.update(_flat(getattr(r, f.name), f"{pre}.{f.name}"))
    return out


def _assert_same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        x, y = fa[k], fb[k]
        assert x.shape == y.shape, k
        assert torch.equal(torch.nan_to_num(x, nan=7.0), torch.nan_to_num(y, nan=7.0)), k


def _captured(task: str, B: int = 6, steps: int = 2):
    """The margin object and the arguments of its last call in a filtered env."""
    cfg = compose_cfg(task, qp="batched", margin="da")
    env = make_env(cfg, B, 0)
    calls = []
    orig = TimeSampledMargin.__call__

    def record(self, *args, **kw):
        calls.append((self, args, kw))
        return orig(self, *args, **kw)

    td = env.reset()
    td["action"] = fixed_gain_action(cfg).expand(B, -1).clone()
    TimeSampledMargin.__call__ = record
    try:
        for _ in range(steps):
            env.step(td)
    finally:
        TimeSampledMargin.__call__ = orig
    assert calls, f"{task}: the filter never called the margin"
    return calls[-1]


@pytest.mark.parametrize("task", task_names())
def test_compact_margin_equals_dense(task):
    m, args, kw = _captured(task)
    assert m.compact  # the default, in effect from 64 monomials (cruise control has 21)
    assert m._compact_on(args[0]) == (task != "cruise")
    compact = m(*args, **kw)
    m.compact = False
    try:
        dense = m(*args, **kw)
    finally:
        m.compact = True
    assert bool(compact.ok.any())  # certified steps, not only failures
    _assert_same(compact, dense)


def test_compact_robust_and_reuse_equal_dense(monkeypatch):
    m, (x, params, thetas, theta_N, T), _ = _captured("docking_adversarial")
    B, n = x.shape
    rob = Uncertainty(
        state=torch.full((n,), 1e-3, dtype=torch.float64),
        thrust_rel=0.02,
        thrust_angle=0.01,
        force=torch.full((B,), 0.01, dtype=torch.float64),
        drift=torch.full((n,), 1e-5, dtype=torch.float64),
    )
    if None in m.smoothing:
        monkeypatch.setattr(m, "smoothing", [1e-9] * len(m.smoothing))
    outs = []
    for compact in (True, False):
        m.compact = compact
        full = m(x, params, thetas, theta_N, 2.0 * T)
        robust = m(x, params, thetas, theta_N, T, uncertainty=rob)
        x_next = x + 0.01 * full.radius  # inside the window's box
        reused = m.reuse(full, x, x_next, params, thetas, theta_N, T)
        outs.append((full, robust, reused))
    m.compact = True
    assert bool(outs[0][2].reused.any())
    for a, b in zip(*outs, strict=True):
        _assert_same(a, b)


def test_compact_where_it_pays_and_traced(monkeypatch):
    """On from 64 monomials; while a graph is traced the columns are chosen by structure
    only (no value is read), and the margin is still the dense one to the last bit."""
    m, args, kw = _captured("docking", B=3, steps=1)
    x = args[0]
    assert m._compact_on(x)
    assert not m._compact_on(x, order=1)  # 8 monomials: not worth it
    eager = m(*args, **kw)
    monkeypatch.setattr(margin_mod.torch.compiler, "is_exporting", lambda: True)
    traced = m(*args, **kw)  # eager code that takes the traced graph's decisions
    m.compact = False
    try:
        dense = m(*args, **kw)
    finally:
        m.compact = True
    _assert_same(eager, traced)
    _assert_same(traced, dense)


def test_plans_first_built_while_exporting_serve_later_calls(monkeypatch):
    """Plans and supports first needed inside `torch.export` are real constants: a second
    export and an eager call after it run (a cached fake tensor would fail them), and the
    exported margin equals the eager one."""
    from safe_metarl.maths import da as dam

    m, (x, params, thetas, theta_N, T), _ = _captured("docking", B=2, steps=1)
    names = sorted(params.keys())

    class Margin(torch.nn.Module):
        def forward(self, x, p, th0, thN):
            res = m(x, dict(zip(names, p.unbind(-1), strict=True)), [th0], thN, T)
            return res.nu, res.lip_Lf

    args = (x, torch.stack([params[k] for k in names], -1), thetas[0], theta_N)
    monkeypatch.setattr(dam, "_BASES", {})  # every basis, support and plan built anew...
    monkeypatch.setattr(margin_mod, "_POWER_INDEX", {})
    outs = [torch.export.export(Margin(), args, strict=False).module()(*args) for _ in range(2)]
    eager = Margin()(*args)  # ...the first time inside the export above
    for out in outs:
        for a, b in zip(out, eager, strict=True):
            assert torch.equal(a, b)
