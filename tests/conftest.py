import pytest
import torch

from safe_metarl.runtime import tune_allocator

# Small networks and small batches: one intra-op thread is as fast, and two threads stall
# badly whenever the other core is busy (measured on the 2-core CI machine).
torch.set_num_threads(1)
# The entry points' allocator (`allocator=tuned`): large temporaries from the heap, not
# fresh pages; the same numbers (tests/test_runtime.py checks both settings).
tune_allocator("tuned")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
