import pytest
import torch as th


@pytest.fixture(autouse=True)
def _one_thread():
    """Tests run on a 2-core machine beside other work: one torch thread keeps them predictable."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture
def shipped_walker_priors(tmp_path, monkeypatch):
    """The walker priors as if shipped: tiny ones in a temporary folder (the real ones may not be installed)."""
    from _tiny import write_walker_priors

    import sb3_kreg.common.prior as prior_module

    folder = write_walker_priors(tmp_path / "priors")
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", folder)
    return folder
