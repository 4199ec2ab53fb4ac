"""Fixtures shared by the template tests."""

import pytest

from hew.templates import get_template


@pytest.fixture(scope="module")
def makehuman(tmp_path_factory):
    """The built-in head, built into a fresh cache once per test module."""
    import os

    old = os.environ.get("HEW_CACHE_DIR")
    os.environ["HEW_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    try:
        yield get_template("makehuman")
    finally:
        if old is None:
            os.environ.pop("HEW_CACHE_DIR")
        else:
            os.environ["HEW_CACHE_DIR"] = old
