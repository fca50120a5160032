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
    if GLIBC:
        assert line == "allocator: mmap_threshold 1024 MB, trim_threshold 2047 MB, top_pad 64 MB"
        assert "128 kB" in runtime.tune_allocator("tuned", runtime.SYSTEM)
        runtime.tune_allocator("tuned")
    else:
        assert "unchanged" in line
    assert runtime.tune_allocator("system") == "allocator: the C library's defaults"
    with pytest.raises(ValueError, match="allocator must be one of"):
        runtime.tune_allocator("jemalloc")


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
