import pytest
import torch as th


@pytest.fixture(autouse=True)
def _one_thread():
    """Tests run on a 2-core machine beside other work: one torch thread keeps them predictable."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)
