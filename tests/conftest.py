"""Fixtures shared by the test modules, and the `cuda` marker's skip."""
import pytest
import torch


def pytest_collection_modifyitems(config, items):
    """Tests marked `cuda` (pytest.ini) run where a CUDA device is visible; elsewhere they are skipped, with the
    reason in the summary, so that the suite stays green on a machine without a GPU."""
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device; none is visible")
    for item in items:
        if item.get_closest_marker("cuda"):
            item.add_marker(skip)


@pytest.fixture(scope="module")
def one_thread():
    """Tests share 2 cores with others: several OpenMP threads then slow everything down. A module that
    trains networks uses it for all its tests (`pytestmark = pytest.mark.usefixtures("one_thread")`)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
