import pytest
import torch as th
from _tiny import train_tiny


@pytest.fixture(autouse=True)
def _one_thread():
    """Tests run on a 2-core machine beside other work: one torch thread keeps them predictable."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(autouse=True, scope="session")
def _sb3_log_folder(tmp_path_factory):
    """SB3 makes a folder in the system's temp dir for each model logging to stdout only; keep them in
    pytest's temp dir (``SB3_LOGDIR``, which subprocesses inherit)."""
    folder = tmp_path_factory.mktemp("sb3-logs")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SB3_LOGDIR", str(folder))
        yield


@pytest.fixture
def shipped_walker_priors(tmp_path, monkeypatch):
    """The walker priors as if shipped: tiny ones in a temporary folder (the real ones may not be installed)."""
    from _tiny import write_walker_priors

    import sb3_kreg.common.prior as prior_module

    folder = write_walker_priors(tmp_path / "priors")
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", folder)
    return folder


@pytest.fixture(scope="session")
def trained(tmp_path_factory):
    """One finished tiny run (half mass, 3 epochs), shared by the tests that only read it."""
    tmp_path = tmp_path_factory.mktemp("trained")
    run_dir = tmp_path / "run"
    assert train_tiny(tmp_path, run_dir, "--mass_scale", "0.5", "--quiet") == 0
    return run_dir
