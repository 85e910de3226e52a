import os
from pathlib import Path

import pytest
import torch

# Two threads on CI's two free cores; TRNET_TEST_THREADS=1 on a machine busy with other jobs
# (spinning OpenMP threads make a loaded machine several times slower).
torch.set_num_threads(int(os.environ.get("TRNET_TEST_THREADS", 0)) or
                      max(1, min(2, os.cpu_count() or 1)))

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"{SHARED_DATA} is absent")
    return SHARED_DATA
