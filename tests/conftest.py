import os

import numpy as np
import pytest

# two torch / OpenMP threads (the machine's two cores); under pytest-xdist each worker process
# takes its share of them instead (``make test`` runs two workers)
os.environ.setdefault("OMP_NUM_THREADS", str(max(1, 2 // int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))))


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
