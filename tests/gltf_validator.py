"""The Khronos glTF validator for the GLB tests: ``tools/validate_gltf.js`` run by node with the
npm package gltf-validator (CI installs both; README, "Tests")."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def validator() -> tuple[list[str], str] | None:
    """(command, NODE_PATH) running tools/validate_gltf.js, None without node or validator."""
    node = shutil.which("node")
    if node is None:
        return None
    paths = [
        os.environ.get("HEW_GLTF_VALIDATOR_PATH", ""),
        str(ROOT / "node_modules"),
        "/tmp/gv/node_modules",
    ]
    for p in paths:
        if p and (Path(p) / "gltf-validator").exists():
            return [node, str(ROOT / "tools" / "validate_gltf.js")], p
    return None


needs_validator = pytest.mark.skipif(
    validator() is None, reason="node and the npm package gltf-validator "
    "(HEW_GLTF_VALIDATOR_PATH) are absent; CI installs them")


def validate(files: list) -> tuple[list[dict], subprocess.CompletedProcess]:
    """The validator's report of each of ``files`` (one JSON line each), and the run."""
    cmd, node_path = validator()
    run = subprocess.run(cmd + [str(p) for p in files], capture_output=True, text=True,
                         env={**os.environ, "NODE_PATH": node_path}, timeout=120)
    reports = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    return reports, run
