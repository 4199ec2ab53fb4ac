"""Packaging: every subpackage of hew is listed in setup.cfg, and the Warp kernels install as
``hew_kernels`` (never as a top-level ``kernels``, which is Hugging Face's package)."""

import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_setup_cfg_lists_every_package():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    listed = set(cfg["options"]["packages"].split())
    inits = (ROOT / "hew").rglob("__init__.py")
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in inits}
    assert found <= listed, f"add to setup.cfg [options] packages: {sorted(found - listed)}"
    assert "hew_kernels" in listed and "kernels" not in listed
    assert "hew_kernels = kernels" in cfg["options"]["package_dir"]


def test_kernels_folder_is_not_an_importable_top_level_package():
    # With an __init__.py, running from the checkout would shadow Hugging Face's `kernels`.
    assert not (ROOT / "kernels" / "__init__.py").exists()
