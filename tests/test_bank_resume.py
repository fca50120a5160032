"""A bank rollout stopped part-way resumes from its saved progress to the same numbers."""

import contextlib
import os
import time

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import open_dict

from safe_metarl.algos.common import make_models
from safe_metarl.evaluation.rollout import FixedGainPolicy, fixed_policy, run_bank
from tests.tiny import TINY


class _Stop(Exception):
    pass


@contextlib.contextmanager
def _counted(policy, stop_at: int | None = None):
    """Count `policy`'s calls (`calls[0]`) and raise at the `stop_at`-th (a run killed
    mid-rollout); the policy's tensors, hence the partial file's key, stay its own."""
    calls, inner = [0], policy.forward

    def forward(td):
        calls[0] += 1
        if calls[0] == stop_at:
            raise _Stop
        return inner(td)

    policy.forward = forward
    try:
        yield calls
    finally:
        del policy.forward


def _cfg(task: str, extra=()):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=[*TINY, f"task={task}", *extra])
    with open_dict(cfg):
        cfg.eval.partial_every_s = 1e-9  # save after every step
    return cfg


def _same(a, b):
    (sa, pa, ra), (sb, pb, rb) = a, b
    assert sa == sb
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)
    assert torch.equal(ra.get("state"), rb.get("state"))
    assert torch.equal(ra.get(("next", "control")), rb.get(("next", "control")))


@pytest.mark.parametrize(
    "task,learned", [("cruise", True), ("docking_adversarial", False), ("inspection", False)]
)
def test_a_stopped_rollout_resumes_to_the_same_numbers(tmp_path, task, learned):
    extra = ["task.settings.horizon=6"] if task == "inspection" else []
    cfg = _cfg(task, extra)
    # a recurrent actor (random weights: its state travels in the saved step) or the gains
    policy = make_models(cfg)[0].eval() if learned else fixed_policy(cfg)
    with _counted(policy) as calls:
        ref = run_bank(cfg, policy, progress=False)
    horizon = calls[0]
    path = tmp_path / "eval.partial.pt"
    stop = 4 if task == "inspection" else 17
    with _counted(policy, stop_at=stop), pytest.raises(_Stop):
        run_bank(cfg, policy, progress=False, partial=path)
    (file,) = tmp_path.glob("eval.partial-*.pt")  # the key in the name
    saved = torch.load(file, weights_only=False)
    assert saved["t"] == stop - 1 and len(saved["steps"].unbind(1)) == stop - 1
    with _counted(policy) as calls:
        out = run_bank(cfg, policy, progress=False, partial=path)
    assert calls[0] == horizon - (stop - 1)  # it resumed: the first steps were not rerun
    _same(ref, out)
    assert not list(tmp_path.glob("*.pt"))  # removed once the rollout ends


def test_a_partial_of_another_policy_is_not_used(tmp_path):
    cfg = _cfg("cruise")
    path = tmp_path / "eval.partial.pt"
    a = fixed_policy(cfg)
    b = FixedGainPolicy(a.action * 0.5)
    with _counted(a, stop_at=9), pytest.raises(_Stop):
        run_bank(cfg, a, progress=False, partial=path)
    (kept,) = tmp_path.glob("eval.partial-*.pt")
    ref = run_bank(cfg, b, progress=False)
    with _counted(b) as calls:
        out = run_bank(cfg, b, progress=False, partial=path)
    assert calls[0] == ref[2].batch_size[1]  # from the start
    _same(ref, out)
    assert kept.is_file()  # another policy's progress: neither read nor removed
    old = time.time() - 2 * 3600  # ... until abandoned for two hours: then swept
    os.utime(kept, (old, old))
    run_bank(cfg, b, progress=False, partial=path)
    assert not kept.exists()
