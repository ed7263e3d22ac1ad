import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Stage-1 tests are small: one torch thread avoids OpenMP oversubscription on a busy CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
