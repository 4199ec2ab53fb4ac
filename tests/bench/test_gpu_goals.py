"""bench/gpu_goals.py: its quick mode runs every part on the CPU and writes one JSON with each
part's numbers (not a timing test: the sizes are tiny)."""

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "gpu_goals.py"


def _script():
    spec = importlib.util.spec_from_file_location("gpu_goals", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quick_mode_measures_every_part(tmp_path, capsys):
    out = tmp_path / "goals.json"
    assert _script().main(["--quick", "--device", "cpu", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    for part in ("fit_step", "fit", "bench", "generate"):
        assert "error" not in report[part], (part, report[part])
        assert report["seconds"][part] > 0
    assert report["fit_step"]["ms"] > 0 and report["fit_step"]["views"] == 4
    fit = report["fit"]
    assert fit["steps"] == 2 and fit["steps_s"] > 0 and fit["setup_s"] > 0
    assert fit["after_steps_s"] >= fit["export_s"] > 0
    assert report["bench"]["schema"] == "hew.bench/2" and report["bench"]["hew"]["host_ms"] > 0
    gen = report["generate"]
    for key in ("guidance_ms", "geometry_pipelined_ms", "mixed_pipelined_ms", "host_ms",
                "minutes_20k"):
        assert gen[key] > 0, key
    assert gen["engine"]["captured"] is False and gen["guidance_busy_ms"] is None
    # the CPU meets or misses no GPU goal
    assert fit["goal_met"] is None and report["fit_step"]["goal_met"] is None
    assert "generate:" in capsys.readouterr().out  # progress, part by part


def test_a_failing_part_is_recorded_and_the_others_run(tmp_path, monkeypatch):
    module = _script()

    def broken(args, device):
        raise RuntimeError("no model here")

    monkeypatch.setattr(module, "generate", broken)
    out = tmp_path / "goals.json"
    assert module.main(["--quick", "--device", "cpu", "--out", str(out),
                        "--parts", "generate", "fit_step"]) == 0
    report = json.loads(out.read_text())
    assert report["generate"] == {"error": "RuntimeError: no model here"}
    assert report["fit_step"]["ms"] > 0
