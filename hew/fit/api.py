"""``hew fit`` as one function: check the output folder, load the template and the target (a
mesh, with optional landmarks, or posed images), fit, write the run. ``hew.cli`` parses the
arguments and calls :func:`run_fit`."""

from __future__ import annotations

import time
from pathlib import Path

from hew.fit.align import FitError, load_target_landmarks
from hew.fit.images import fit_images
from hew.fit.loop import FitConfig, fit_mesh
from hew.fit.outputs import write_fit_outputs

__all__ = ["run_fit"]


def run_fit(out: str | Path, config: FitConfig, *, template: str | Path = "makehuman",
            target: str | Path | None = None, target_images: str | Path | None = None,
            target_landmarks: str | Path | None = None, align: bool = True,
            turntable: bool = True, force: bool = False, progress: bool = True) -> dict:
    """Fit ``template`` (a name or a mesh file) to ``target`` (a mesh file; ``target_landmarks``
    a landmarks file for it) or to ``target_images`` (a posed-images folder) and write the run
    into ``out``; returns its metrics. ``out`` is checked before any work (a file, a folder hew
    did not write, a finished run without ``force``, an input inside it: FitError)."""
    from hew.evaluate.report import _load_eval_mesh
    from hew.run.outputs import check_output_dir
    from hew.templates import get_template

    if (target is None) == (target_images is None):
        raise FitError("give one target: a mesh (--target) or posed images (--target-images)")
    start = time.perf_counter()
    out = Path(out)
    inputs = [target, target_images, target_landmarks, template]
    check_output_dir(out, force, "fit", FitError, inputs=inputs)  # before any work
    head = get_template(template)
    mesh_target = landmarks = None
    if target is not None:
        mesh = _load_eval_mesh(target)
        if target_landmarks:
            landmarks = load_target_landmarks(target_landmarks)
        result = fit_mesh(head, mesh["vertices"], mesh["faces"], config,
                          target_landmarks=landmarks, align=align, progress=progress)
        mesh_target = (mesh["vertices"], mesh["faces"])
    else:
        result = fit_images(head, target_images, config, progress=progress)
    return write_fit_outputs(result, head, out, config=config, target=mesh_target,
                             true_landmarks=landmarks, turntable=turntable, force=force,
                             started=start, inputs=inputs)
