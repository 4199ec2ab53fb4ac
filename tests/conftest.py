"""Every test that takes ``device`` runs once per device: CPU always, CUDA when present."""

import os
import zlib

import numpy as np
import pytest

from hew.device import devices_to_test


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", devices_to_test())


@pytest.fixture
def rng(request):
    """A random generator per test, seeded from the test's name (plus ``HEW_TEST_SEED``, to draw
    other inputs) so that a failure reproduces."""
    seed = zlib.crc32(request.node.nodeid.encode()) ^ int(os.environ.get("HEW_TEST_SEED", "0"))
    return np.random.default_rng(seed)
