"""`safe_metarl.runtime`: the allocator setting changes where memory comes from, never a
number; bad values are refused; entry points apply `threads` and `allocator`."""

import platform

import pytest
import torch
from omegaconf import OmegaConf

from safe_metarl import runtime
from safe_metarl.api import env_config
from safe_metarl.evaluation.rollout import fixed_policy, run_bank

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def test_tune_allocator_sets_the_thresholds_or_says_why_not():
    line = runtime.tune_allocator("tuned")
    if GLIBC:  # 1024 MB; glibc before 2.35 takes 32 MB at most
        assert line.startswith("allocator: mmap_threshold ") and "refused" not in line
        assert line.endswith("trim_threshold 2047 MB, top_pad 64 MB")
        assert "128 kB" in runtime.tune_allocator("tuned", runtime.SYSTEM)
        runtime.tune_allocator("tuned")
    else:
        assert "unchanged" in line
    assert runtime.tune_allocator("system").startswith("allocator: the C library's defaults")
    with pytest.raises(ValueError, match="allocator must be one of"):
        runtime.tune_allocator("jemalloc")


class _OldGlibc:
    """glibc before 2.35: an mmap threshold above 32 MB is refused (returns 0)."""

    def __init__(self, refuse_all=False):
        self.calls, self.refuse_all = [], refuse_all

    def mallopt(self, param, value):
        self.calls.append((param, value))
        too_big = param == runtime._M_MMAP_THRESHOLD and value > runtime._OLD_GLIBC_MAX
        return 0 if (too_big or self.refuse_all) else 1


def test_an_older_glibc_gets_its_largest_mmap_threshold_and_nothing_half_set(monkeypatch):
    old = _OldGlibc()
    monkeypatch.setattr(runtime, "_glibc", lambda: old)
    line = runtime.tune_allocator("tuned")
    assert line == "allocator: mmap_threshold 32 MB, trim_threshold 2047 MB, top_pad 64 MB"
    assert old.calls[:2] == [(-3, 1 << 30), (-3, 32 << 20)]  # the threshold first, then 32 MB
    # a C library that refuses the threshold at any size: the others are not set either
    none = _OldGlibc(refuse_all=True)
    monkeypatch.setattr(runtime, "_glibc", lambda: none)
    assert runtime.tune_allocator("tuned") == (
        "allocator: mallopt refused the mmap threshold; unchanged"
    )
    assert [p for p, _ in none.calls] == [-3, -3]


def test_configure_process_reads_threads_and_allocator():
    before = torch.get_num_threads()
    try:
        line = runtime.configure_process(OmegaConf.create({"threads": 1, "allocator": "system"}))
        assert torch.get_num_threads() == 1 and "defaults" in line
    finally:
        torch.set_num_threads(before)


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
def test_the_allocator_changes_no_number():
    """A docking bank with the margin (the DA's many large temporaries) under glibc's
    starting thresholds and under the tuned ones: bit-identical per-episode results."""
    cfg = env_config("docking", noise=True, margin="da")
    cfg = OmegaConf.merge(cfg, {"eval": {"episodes": 6, "bank_seed": 11, "bank_file": None}})
    cfg.task.settings.horizon = 12
    out = {}
    try:
        for name, values in (("system", runtime.SYSTEM), ("tuned", runtime.TUNED)):
            runtime.tune_allocator("tuned", values)
            _, per, rollout = run_bank(cfg, fixed_policy(cfg), progress=False)
            out[name] = (per, rollout)
    finally:
        runtime.tune_allocator("tuned")
    (pa, ra), (pb, rb) = out["system"], out["tuned"]
    assert set(pa) == set(pb)
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    assert torch.equal(ra["action"], rb["action"])
