import pytest
import torch

# The suite is many small tensor ops: one intra-op thread is faster and immune to oversubscription
# when other processes share the cores.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _float64_default():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)
