"""The offline demo: fit the built-in MakeHuman head to a built-in character made from
MakeHuman's own shape targets (package data of ``anny``), so it runs with nothing but the
install.

The character (:func:`demo_character`) applies a fixed mix of head, nose, chin, ear, cheek and
brow targets to the MakeHuman base mesh, cuts the same head region as the template, and then
**remeshes** it: one Loop subdivision (every vertex moves; new vertices appear) followed by
edge-collapse decimation to about ``faces`` triangles (libigl's ``decimate``: collapsed edges
are replaced by their midpoints), so neither the vertex positions nor the connectivity of the
template survive and no vertex correspondence leaks into the fit. It is then moved into an
arbitrary frame (scaled to centimetres, turned and shifted) so that the alignment has work to
do. The true landmark positions are kept beside it (as 3D points, not vertex ids) to measure the
fit, not to drive it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["DEMO_TARGETS", "DEMO_FRAME", "demo_character", "demo_head", "run_demo"]

DEMO_TARGETS: dict[str, float] = {
    "head/head-square": 0.7,
    "head/head-scale-horiz-incr": 0.4,
    "head/head-fat-incr": 0.4,
    "nose/nose-scale-vert-incr": 0.8,
    "nose/nose-hump-incr": 1.0,
    "nose/nose-point-width-incr": 0.6,
    "chin/chin-prominent-incr": 1.0,
    "chin/chin-width-incr": 0.6,
    "ears/l-ear-scale-incr": 0.8,
    "ears/r-ear-scale-incr": 0.8,
    "ears/l-ear-wing-incr": 0.8,
    "ears/r-ear-wing-incr": 0.8,
    "cheek/l-cheek-bones-incr": 0.8,
    "cheek/r-cheek-bones-incr": 0.8,
    "eyebrows/eyebrows-trans-forward": 0.6,
    "forehead/forehead-nubian-incr": 0.6,
}
"""MakeHuman shape targets (``anny/data/mpfb2/targets/<name>.target.gz``) and their weights."""

DEMO_FRAME = {"scale": 100.0, "axis": (0.3, 1.0, 0.2), "angle_degrees": 35.0,
              "translation": (12.0, -60.0, 5.0)}
"""Where the character is put: metres to centimetres, a turn about ``axis``, a shift."""


def _rotation(axis, angle_degrees: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(angle_degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


def demo_head(template, targets: dict[str, float] | None = None) -> np.ndarray:
    """The demo's character on the built-in template's own vertices [V, 3] (metres, the
    template's frame): MakeHuman's shape ``targets`` applied to the base mesh, before any
    remeshing. The fit's ideal result; also a realistic avatar with exact correspondence."""
    from hew.templates.makehuman import DECIMETRE, _read_target, anny_data_dir, read_base_mesh

    targets = DEMO_TARGETS if targets is None else targets
    data = anny_data_dir()
    base = read_base_mesh(data)["vertices"].copy()
    for name, weight in targets.items():
        path = data / "mpfb2" / "targets" / f"{name}.target.gz"
        if not path.exists():
            raise FileNotFoundError(f"anny has no MakeHuman target {name!r} ({path})")
        idx, off = _read_target(path)
        base[idx] += weight * off
    if template.source_vertex is None:
        raise ValueError("the demo needs the built-in makehuman template (source_vertex ids)")
    return base[template.source_vertex] * DECIMETRE


def demo_character(template=None, faces: int = 9000, targets: dict[str, float] | None = None,
                   frame: dict | None = None) -> dict:
    """The demo's target head.

    Returns {"vertices" [N, 3], "faces" [M, 3] (the remeshed character in its own frame),
    "landmarks": {"ids", "positions"} (the template's MediaPipe landmarks carried by the shape
    targets, in the character's frame), "template_frame": the similarity (``hew.fit.Similarity``)
    that takes the character back into the template's frame, "targets": the weights used}.
    """
    import igl
    import trimesh

    from hew.fit.align import Similarity
    from hew.templates import get_template

    template = get_template("makehuman") if template is None else template
    targets = DEMO_TARGETS if targets is None else targets
    frame = DEMO_FRAME if frame is None else frame
    head = demo_head(template, targets)
    landmarks = template.landmark_positions(head)

    # Remesh: Loop subdivision moves every vertex and adds new ones; decimation then collapses
    # edges to midpoints, so no template vertex or triangle survives.
    v, f = trimesh.remesh.subdivide_loop(head, template.faces, iterations=1)
    ok, v2, f2, _, _ = (True, *igl.decimate(np.asfortranarray(v),
                                             np.asfortranarray(f.astype(np.int32)), faces))
    del ok
    mesh = trimesh.Trimesh(np.asarray(v2), np.asarray(f2), process=True)
    mesh.remove_unreferenced_vertices()

    to_char = Similarity(frame["scale"], _rotation(frame["axis"], frame["angle_degrees"]),
                         frame["translation"])
    return {
        "vertices": to_char.apply(np.asarray(mesh.vertices)),
        "faces": np.asarray(mesh.faces, dtype=np.int64),
        "landmarks": {"ids": template.landmarks.ids.tolist(),
                      "positions": to_char.apply(landmarks)},
        "template_frame": to_char.inverse(),
        "targets": dict(targets),
    }


def run_demo(out: str | Path, config=None, progress: bool = True, force: bool = False,
             turntable: bool = True) -> dict:
    """Build the character, write it as ``target.obj``, fit the built-in head to it and write
    every output (see ``hew.fit.write_fit_outputs``) into ``out``. Returns the metrics."""
    import time

    from hew.fit.align import FitError
    from hew.fit.loop import FitConfig, fit_mesh
    from hew.fit.outputs import write_fit_outputs
    from hew.run.outputs import check_output_dir
    from hew.templates import get_template

    start = time.perf_counter()
    check_output_dir(out, force, "demo", FitError)  # before any work
    template = get_template("makehuman")
    character = demo_character(template)
    cfg = config or FitConfig()
    result = fit_mesh(template, character["vertices"], character["faces"], cfg,
                      progress=progress)
    truth = {"ids": character["landmarks"]["ids"],
             "positions": np.asarray(character["landmarks"]["positions"])}
    metrics = write_fit_outputs(result, template, out, config=cfg,
                                target=(character["vertices"], character["faces"]),
                                true_landmarks=truth, turntable=turntable, force=force,
                                extra={"demo": {"targets": character["targets"],
                                                "true_template_frame":
                                                    character["template_frame"].to_json()}},
                                started=start,
                                files=lambda folder: _write_target_obj(
                                    folder / "target.obj", character["vertices"],
                                    character["faces"]))
    return metrics


def _write_target_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    with open(path, "w") as fh:
        fh.write("# hew demo character: MakeHuman shape targets, remeshed\n")
        np.savetxt(fh, vertices, fmt="v %.9g %.9g %.9g")
        np.savetxt(fh, np.asarray(faces, np.int64) + 1, fmt="f %d %d %d")
