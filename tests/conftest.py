import importlib.util
import os

import pytest
import torch
from helpers import SHARED_DATA

# Two threads on CI's two free cores; TRNET_TEST_THREADS=1 on a machine busy with other jobs
# (spinning OpenMP threads make a loaded machine several times slower).
torch.set_num_threads(int(os.environ.get("TRNET_TEST_THREADS", 0)) or
                      max(1, min(2, os.cpu_count() or 1)))

HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None
# Tests that draw a picture (`trnet demo` writes demo.png) carry @pytest.mark.viz; these three
# are marked here until tests/test_demo.py marks them itself.
VIZ_TESTS = {
    "test_demo.py::test_demo_runs_on_the_bundled_real_scenes",
    "test_demo.py::test_demo_sim_runs_on_the_bundled_simulated_scenes",
    "test_demo.py::test_train_demo_trains_on_out_of_fold_proposals_and_the_demo_loads_its_weights",
}


def pytest_collection_modifyitems(config, items):
    """Without matplotlib (the viz extra) the tests marked ``viz`` skip, saying why."""
    for item in items:
        if f"{item.path.name}::{item.name}" in VIZ_TESTS:
            item.add_marker(pytest.mark.viz)
    if HAS_MATPLOTLIB:
        return
    skip = pytest.mark.skip(reason="needs matplotlib, the viz extra: pip install -e '.[viz]'")
    for item in items:
        if item.get_closest_marker("viz"):
            item.add_marker(skip)


@pytest.fixture
def shared_data():
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA
