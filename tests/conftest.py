"""Shared test fixtures."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """The test machine's cores are shared: one intra-op thread keeps the many tiny torch ops fast."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def two_threads():
    """At most two intra-op threads (the CI machine's cores), for the pose solver's batched renders."""
    n = torch.get_num_threads()
    torch.set_num_threads(min(n, 2))
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True, scope="session")
def _mesh_cache_in_a_temporary_folder(tmp_path_factory):
    """The on-disk mesh cache (scene/mesh_cache.py) of the test run lives in a folder of its own, not the user's."""
    mp = pytest.MonkeyPatch()
    mp.setenv("INVRENDER_CACHE", str(tmp_path_factory.mktemp("invrender-cache")))
    yield
    mp.undo()
