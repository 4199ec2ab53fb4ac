"""Run folders (hew.run.outputs.RunFolder): each run is written beside --out and renamed into place
when complete; --out is checked before any work; an input among the outputs is refused;
--force replaces the whole old run; Ctrl-C exits with 130 and loses no finished run. Cheap
commands only: `hew fit` for a few steps on a small target (as tests/fit/test_fit.py), `hew
generate` with the tiny random models of tests/tiny_models.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_fit import _lumpy, _random_rotation
from tiny_models import build_tiny_models

from hew import fit
from hew import generate as P
from hew.cli import main
from hew.fit import api as fit_api
from hew.fit import outputs as fit_outputs
from hew.generate import api as gen_api
from hew.generate import config as gen_config
from hew.run import outputs


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` by its relative path, with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _work_started(*_, **__):
    raise AssertionError("the run started its work before --out was checked")


def _ctrl_c(*_, **__):
    raise KeyboardInterrupt


def run_interrupted(args: list[str]) -> int:
    """``main(args)``, where a Ctrl-C that escapes it fails the test (instead of stopping the
    whole test session, as an escaped KeyboardInterrupt does)."""
    try:
        return main(args)
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped hew's main: the user gets a traceback, not exit code 130")


# --------------------------------------------------------------------------------------------
# hew fit


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """A small template and a moved, stretched copy of it as the scan (tests/fit/test_fit.py's)."""
    folder = tmp_path_factory.mktemp("scan")
    v, f = _lumpy(2)
    trimesh.Trimesh(v, f, process=False).export(folder / "template.obj")
    moved = fit.Similarity(3.0, _random_rotation(np.random.default_rng(3)), [1, 2, 3])
    trimesh.Trimesh(moved.apply(v * [1.1, 1, 1]), f, process=False).export(folder / "scan.ply")
    return folder


def fit_args(scan: Path, out: Path, *extra: str) -> list[str]:
    return ["fit", "--target", str(scan / "scan.ply"), "--template", str(scan / "template.obj"),
            "--out", str(out), "--steps", "2", "--resolution", "32", "--quiet", *extra]


@pytest.fixture(scope="module")
def finished_fit(scan, tmp_path_factory):
    """A finished `hew fit` run (turntable included), copied by each test that changes it."""
    out = tmp_path_factory.mktemp("fitted") / "run"
    assert main(fit_args(scan, out)) == 0
    return out


@pytest.fixture
def old_run(finished_fit, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished_fit, out)
    return out


def test_a_finished_run_is_marked_last_and_nothing_is_left_beside_it(finished_fit):
    assert json.loads((finished_fit / outputs.FINISHED_MARKER).read_text())["status"] == \
        "finished"
    assert sorted(p.name for p in finished_fit.parent.iterdir()) == ["run"]


def test_force_rerun_interrupted_mid_export_keeps_the_old_run(scan, old_run, monkeypatch,
                                                              capsys):
    """Ctrl-C after avatar.obj of the new run is written (the GLB next): exit 130, no
    traceback, the old run byte for byte, nothing half-written beside it, still finished."""
    import hew.mesh.io

    before = _snapshot(old_run)
    real_write_obj = hew.mesh.io.write_obj

    def obj_then_interrupt(*args, **kwargs):
        real_write_obj(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(hew.mesh.io, "write_obj", obj_then_interrupt)
    capsys.readouterr()
    assert run_interrupted(fit_args(scan, old_run, "--force", "--no-turntable")) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "Traceback" not in err
    assert _snapshot(old_run) == before
    assert sorted(p.name for p in old_run.parent.iterdir()) == ["run"]
    monkeypatch.undo()
    assert main(fit_args(scan, old_run)) == 1  # still a finished run: not replaced unforced
    assert "already holds a finished fit" in capsys.readouterr().err


def test_interrupted_first_run_leaves_nothing(scan, tmp_path, monkeypatch):
    monkeypatch.setattr(fit_outputs, "render_turntable", _ctrl_c)
    out = tmp_path / "new"
    assert run_interrupted(fit_args(scan, out)) == 130
    assert list(tmp_path.iterdir()) == []


def test_force_replaces_the_whole_run(scan, old_run):
    """The old turntable.gif, and a file the old run had that the new one does not write, go."""
    assert (old_run / "turntable.gif").exists()
    (old_run / "notes.txt").write_text("kept by the user inside the old run")
    old_obj = (old_run / "avatar.obj").read_bytes()
    assert main(fit_args(scan, old_run, "--force", "--no-turntable", "--seed", "5")) == 0
    assert not (old_run / "turntable.gif").exists()
    assert not (old_run / "notes.txt").exists()
    assert (old_run / "avatar.obj").read_bytes() != old_obj
    assert json.loads((old_run / outputs.FINISHED_MARKER).read_text())["status"] == "finished"
    assert sorted(p.name for p in old_run.parent.iterdir()) == ["run"]


def test_input_among_the_outputs_is_refused(scan, old_run, monkeypatch, capsys):
    """`hew fit --target DIR/avatar.obj --out DIR --force` would replace the scan it fits."""
    monkeypatch.setattr(fit_api, "fit_mesh", _work_started)
    before = _snapshot(old_run)
    args = fit_args(scan, old_run, "--force")
    args[args.index("--target") + 1] = str(old_run / "avatar.obj")
    assert main(args) == 1
    err = capsys.readouterr().err
    assert f"the input {old_run / 'avatar.obj'} lies in --out {old_run}" in err
    assert _snapshot(old_run) == before
    # the template file inside --out is refused the same way
    args = fit_args(scan, old_run, "--force")
    shutil.copy(scan / "template.obj", old_run / "template.obj")
    args[args.index("--template") + 1] = str(old_run / "template.obj")
    assert main(args) == 1
    assert "lies in --out" in capsys.readouterr().err


def test_a_folder_hew_did_not_write_is_refused(scan, tmp_path, rng, monkeypatch, capsys):
    """Not empty and not a hew run: refused before the fit, even with --force, untouched."""
    monkeypatch.setattr(fit_api, "fit_mesh", _work_started)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "avatar.obj").write_bytes(rng.bytes(64))
    (out / "config.yaml").write_text(f"mine: {rng.integers(1 << 30)}\n")
    before = _snapshot(out)
    for extra in ((), ("--force",)):
        assert main(fit_args(scan, out, *extra)) == 1
        assert "a folder that hew did not write" in capsys.readouterr().err
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


@pytest.mark.parametrize("case", ["file", "under_a_file", "unwritable"])
def test_out_is_checked_before_any_work(scan, tmp_path, case, monkeypatch, capsys):
    monkeypatch.setattr(fit_api, "fit_mesh", _work_started)
    (tmp_path / "a_file").write_text("not a folder")
    if case == "file":
        out, says = tmp_path / "a_file", "is a file"
    elif case == "under_a_file":
        out, says = tmp_path / "a_file" / "run", f"{tmp_path / 'a_file'} is a file"
    else:
        # The tests may run as root, whom permissions do not stop: the parent's access is
        # answered as for a read-only place.
        locked = tmp_path / "locked"
        locked.mkdir()
        real_access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode, *a, **k: False
                            if Path(p).resolve() == locked.resolve()
                            else real_access(p, mode, *a, **k))
        out, says = locked / "run", f"{locked} is not writable"
    assert main(fit_args(scan, out)) == 1
    err = capsys.readouterr().err
    assert says in err and str(out) in err
    assert sorted(p.name for p in tmp_path.iterdir()) in (["a_file"], ["a_file", "locked"])


def test_demo_checks_out_before_building_the_character(tmp_path, monkeypatch, capsys):
    import hew.run.demo

    monkeypatch.setattr(hew.run.demo, "demo_character", _work_started)
    (tmp_path / "demo").write_text("a file")
    assert main(["demo", "--out", str(tmp_path / "demo"), "--quiet"]) == 1
    assert "is a file" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# The swap itself


def _finished_run(out: Path, text: str) -> None:
    with outputs.RunFolder(out, "test run", force=True) as run:
        (run.path / "avatar.obj").write_text(text)


def test_a_kill_between_the_two_renames_loses_no_run(tmp_path, monkeypatch):
    """The process dies after the old run moved aside and before the new one moved in: the
    next command finds the new finished run in place; had it died before the new run was
    marked finished, the old one would be put back."""
    out = tmp_path / "run"
    _finished_run(out, "old")
    real_rename = os.rename
    calls = []

    def rename_then_die(src, dst):
        calls.append(src)
        if len(calls) == 2:
            raise SystemExit("killed")
        real_rename(src, dst)

    monkeypatch.setattr(os, "rename", rename_then_die)
    with pytest.raises(SystemExit):
        _finished_run(out, "new")
    monkeypatch.setattr(os, "rename", real_rename)
    assert not out.exists()
    outputs.check_output_dir(out, force=True)
    assert (out / "avatar.obj").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    # died at the same place, but with the new run unfinished: the old one comes back
    aside = tmp_path / ".run.replaced"
    real_rename(out, aside)
    partial = outputs.partial_dir(out)
    partial.mkdir()
    outputs._write_marker(partial, "test run", "in progress")
    outputs.check_output_dir(out, force=True)
    assert (out / "avatar.obj").read_text() == "new" and not aside.exists()


def test_ctrl_c_during_the_swap_waits_until_it_is_done(tmp_path, monkeypatch):
    out = tmp_path / "run"
    _finished_run(out, "old")
    real_rename = os.rename

    def rename_and_ctrl_c(src, dst):
        real_rename(src, dst)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(os, "rename", rename_and_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        _finished_run(out, "new")
    monkeypatch.setattr(os, "rename", real_rename)
    assert (out / "avatar.obj").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_run_of_an_older_hew_is_known_by_its_files(tmp_path, rng):
    """Written before hew_run.json: replaced with --force. config.yaml and metrics.json alone
    (many tools write them) are not enough."""
    out = tmp_path / "old"
    out.mkdir()
    for name in ("config.yaml", "metrics.json"):
        (out / name).write_text(f"{name}: {rng.integers(1 << 30)}\n")
    with pytest.raises(outputs.OutputError, match="a folder that hew did not write"):
        outputs.check_output_dir(out, force=True)
    for name in ("avatar.obj", "avatar.glb"):
        (out / name).write_bytes(rng.bytes(32))
    with pytest.raises(outputs.OutputError, match="already holds a finished run; pass --force"):
        outputs.check_output_dir(out, force=False)
    _finished_run(out, "new")
    assert sorted(p.name for p in out.iterdir()) == ["avatar.obj", outputs.FINISHED_MARKER]


def test_a_run_another_process_is_writing_is_not_touched(tmp_path):
    import subprocess

    out = tmp_path / "run"
    partial = outputs.partial_dir(out)
    partial.mkdir()
    # a live process whose command line names hew, as `hew fit ...` does, and one that does
    # not (a process id reused after hew's writer died)
    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "hew"])
    stranger = subprocess.Popen(["sleep", "60"])
    try:
        marker = {"schema": outputs.RUN_SCHEMA, "status": "in progress", "run": "fit",
                  "host": socket.gethostname(), "pid": writer.pid}
        (partial / outputs.FINISHED_MARKER).write_text(json.dumps(marker))
        with pytest.raises(outputs.OutputError, match=f"another hew process \\(id {writer.pid}"):
            outputs.check_output_dir(out, force=True)
        marker["pid"] = stranger.pid
        (partial / outputs.FINISHED_MARKER).write_text(json.dumps(marker))
        outputs.check_output_dir(out, force=True)
    finally:
        for p in (writer, stranger):
            p.kill()
            p.wait()
    _finished_run(out, "after")  # its writer gone, the partial run is hew's leftover
    assert (out / "avatar.obj").read_text() == "after"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


# --------------------------------------------------------------------------------------------
# hew generate


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    return build_tiny_models(tmp_path_factory.mktemp("tiny_sd"))


def generate_args(models, out: Path, steps: int, *extra: str) -> list[str]:
    return ["generate", "a goblin", "--out", str(out), "--sd-model", models["base"], "--vae",
            models["vae"], "--controlnet", models["controlnet"], "--steps", str(steps),
            "--resolution", "48", "--texture-size", "32", "--device", "cpu", "--quiet",
            "--checkpoint-every", "1000", "--no-turntable", "--set", "preview_resolution=32",
            *extra]


def test_generate_checks_out_before_loading_the_models(tiny_models, tmp_path, monkeypatch,
                                                       capsys):
    monkeypatch.setattr(gen_api, "load_guidance", _work_started)
    (tmp_path / "a_file").write_text("not a folder")
    assert main(generate_args(tiny_models, tmp_path / "a_file", 2)) == 1
    assert "is a file" in capsys.readouterr().err


def test_generate_interrupted_force_rerun_keeps_the_old_run_and_resumes(tiny_models, tmp_path,
                                                                        monkeypatch, capsys):
    """Ctrl-C in a --force rerun: 130, a checkpoint in <out>.partial, the old run intact;
    --resume (with --force: it replaces a finished run) finishes the new run in its place."""
    out = tmp_path / "goblin"
    assert main(generate_args(tiny_models, out, 2)) == 0
    before = _snapshot(out)
    real_step = P.AvatarPipeline.step_async

    def step_then_ctrl_c(self):
        records = real_step(self)
        if self.step_index == 2:
            raise KeyboardInterrupt
        return records

    monkeypatch.setattr(P.AvatarPipeline, "step_async", step_then_ctrl_c)
    capsys.readouterr()
    assert run_interrupted(generate_args(tiny_models, out, 4, "--force")) == 130
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "continue with --resume" in captured.out
    assert _snapshot(out) == before
    partial = outputs.partial_dir(out)
    assert [p.name for p in sorted((partial / gen_config.CHECKPOINT_DIR).glob("*.pt"))] == \
        ["step_000002.pt"]
    assert not (partial / "metrics.json").exists()
    monkeypatch.undo()
    # neither a plain rerun nor a plain --resume replaces the finished run
    assert main(generate_args(tiny_models, out, 4)) == 1
    assert main(["generate", "--resume", "--out", str(out), "--quiet"]) == 1
    assert "--resume --force" in capsys.readouterr().err
    assert main(["generate", "--resume", "--force", "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["steps"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["goblin"]
    # an edit of the avatar into its own folder would replace the avatar it starts from
    monkeypatch.setattr(gen_api, "load_guidance", _work_started)
    assert main(["edit", str(out), "--prompt", "a goblin with a long nose", "--parts", "nose",
                 "--out", str(out), "--force", "--quiet"]) == 1
    assert f"the input {out} lies in --out {out}" in capsys.readouterr().err


def test_json_safe_is_strict_json(rng):
    """One JSON cleaner for run metrics, eval reports and bench reports: numpy scalars, bools
    and arrays become Python values, non-finite floats None, so json.dumps(allow_nan=False)
    takes the result."""
    a = rng.standard_normal(3).astype(np.float32)
    k = int(rng.integers(1, 100))
    raw = {"x": np.float32(a[0]), k: (np.int64(k), np.bool_(a[1] > a[2])), "arr": a,
           "bad": [np.float64("nan"), float("inf")], "nested": {"b": np.bool_(True)}}
    clean = outputs.json_safe(raw)
    text = json.dumps(clean, allow_nan=False)
    back = json.loads(text)
    assert back["x"] == pytest.approx(float(a[0]))
    assert back[str(k)] == [k, bool(a[1] > a[2])] and back["nested"] == {"b": True}
    assert back["arr"] == pytest.approx(a.tolist()) and back["bad"] == [None, None]


def test_cli_calls_one_function_per_command(tmp_path, rng, monkeypatch, capsys):
    """hew template / fit are argparse over hew.run.template.run_template and
    hew.fit.api.run_fit: the command prints what the function returns, and the function
    refuses a call without a target (or a name) itself."""
    from hew.fit.api import run_fit
    from hew.run import template as run_template_module
    from hew.templates import TemplateError

    lines = [f"line {k} {rng.integers(1 << 30)}" for k in range(3)]
    seen = {}

    def fake(name, **kwargs):
        seen.update(name=name, **kwargs)
        return lines

    monkeypatch.setattr(run_template_module, "run_template", fake)
    assert main(["template", "flame", "--out", str(tmp_path / "t")]) == 0
    assert capsys.readouterr().out.splitlines() == lines
    assert seen["name"] == "flame" and seen["out"] == str(tmp_path / "t") and not seen["list_all"]
    monkeypatch.undo()
    listed = run_template_module.run_template(list_all=True)
    assert any(line.startswith("makehuman") for line in listed)
    with pytest.raises(TemplateError, match="give a template name"):
        run_template_module.run_template()
    with pytest.raises(fit.FitError, match="give one target"):
        run_fit(tmp_path / "run", fit.FitConfig(steps=1))
    assert not (tmp_path / "run").exists()


def test_demo_leaves_the_deformation_unsymmetrized_unless_asked():
    """The demo's default (measured in docs/benchmarks.md: symmetrizing J and W raised its
    landmark error from 1.07 % to 1.18 % and its chamfer from 0.219 % to 0.328 %)."""
    from hew.cli import build_parser

    def parsed(*flags):
        return build_parser().parse_args(["demo", "--out", "demo", *flags]).symmetrize

    assert parsed() is False
    assert parsed("--symmetrize") is True
    assert parsed("--symmetrize", "--no-symmetrize") is False
