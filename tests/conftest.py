from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("PREFOPT_SMOKE_TEST", "1")
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _restore_torch_rng():
    """Tests use explicit generators; restore the global RNG in case a library draws."""
    state = torch.random.get_rng_state()
    yield
    torch.random.set_rng_state(state)


@pytest.fixture(autouse=True)
def _private_lattice_cache(tmp_path_factory, monkeypatch):
    """No test reads or writes the user's gait-lattice cache."""
    monkeypatch.setenv("PREFOPT_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture
def tkwargs():
    return {"dtype": torch.float64, "device": torch.device("cpu")}
