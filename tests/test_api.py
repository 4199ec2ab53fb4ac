"""``hew``'s public surface: every name in ``hew.__all__`` is the object of the package that
defines it, and ``import hew`` stays cheap (no torch, no Warp until a name is used)."""

import subprocess
import sys
from pathlib import Path

import hew

ROOT = Path(__file__).resolve().parents[1]


def test_every_public_name_resolves_to_its_package_object():
    import importlib

    for name in hew.__all__:
        value = getattr(hew, name)
        if name in hew._LAZY:
            assert value is getattr(importlib.import_module(hew._LAZY[name]), name), name
    assert callable(hew.generate.generate)  # the package hew.generate holds the command
    assert {"edit", "fit_mesh", "fit_images", "get_template", "evaluate_mesh",
            "DeformModel", "rasterize", "HewError"} <= set(hew.__all__)


def test_unknown_name_is_an_attribute_error():
    try:
        hew.not_a_hew_name  # noqa: B018
    except AttributeError as exc:
        assert "not_a_hew_name" in str(exc)
    else:
        raise AssertionError("hew.not_a_hew_name did not raise")


def test_import_hew_does_not_import_torch_or_warp():
    code = "import sys, hew; print('torch' in sys.modules, 'warp' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"], out
