"""Every test that takes ``device`` runs once per device: CPU always, CUDA when present."""

import os
import zlib

# One BLAS/OpenMP thread: reductions then sum in a fixed order, so runs are bitwise
# reproducible (the resume test compares a resumed run with a straight one bit for bit; with
# several threads some CPU kernels sum in a varying order, and Adam turns last-bit differences
# of near-zero gradients into full steps). Set before numpy and torch are imported.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

# The tests mirror hew's packages in folders without __init__.py; some import helpers from a
# test module of another folder (tests/fit/test_fit.py's shapes, tests/mesh/test_io.py's glTF
# validator). pytest puts only the folders of the files it collects on sys.path, so a run of one
# file would miss them: put every test folder there (test file names are unique).
for _folder in sorted(Path(__file__).resolve().parent.iterdir()):
    if _folder.is_dir() and _folder.name[0] not in "_." and str(_folder) not in sys.path:
        sys.path.append(str(_folder))

import numpy as np  # noqa: E402 (after the thread settings)
import pytest  # noqa: E402

from hew.device import devices_to_test  # noqa: E402


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", devices_to_test())


@pytest.fixture
def rng(request):
    """A random generator per test, seeded from the test's name (plus ``HEW_TEST_SEED``, to draw
    other inputs) so that a failure reproduces."""
    seed = zlib.crc32(request.node.nodeid.encode()) ^ int(os.environ.get("HEW_TEST_SEED", "0"))
    return np.random.default_rng(seed)
