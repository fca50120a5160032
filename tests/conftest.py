import pytest
import torch

# Small networks and small batches: one intra-op thread is as fast, and two threads stall
# badly whenever the other core is busy (measured on the 2-core CI machine).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
