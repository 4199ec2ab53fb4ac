"""The tape-debugging example runs and its checks pass (gradcheck_tape on every recorded kernel,
the whole chain against finite differences, a GraphViz file written)."""

import importlib.util
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tape_gradient_debugging.py"


def test_tape_gradient_debugging_example(device, tmp_path):
    spec = importlib.util.spec_from_file_location("tape_gradient_debugging", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--device", device, "--out", str(tmp_path)]) == 0
    assert "digraph" in (tmp_path / "tape.dot").read_text()
