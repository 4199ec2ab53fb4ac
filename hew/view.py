"""``hew view``: a local web viewer of runs and meshes, on viser (its three.js client ships in
its wheel, so it works offline).

A *source* is a run folder as ``hew demo`` / ``hew fit`` / ``hew generate`` write it
(``avatar.glb`` or ``avatar.obj``, ``albedo.png``, ``landmarks.json``, ``parts.json``,
``metrics.json``; a run still being written lives in ``<out>.partial``, its ``hew_run.json``
not yet "finished") or a bare mesh file (``.glb`` with its ``<stem>.landmarks.json`` and
``<stem>.parts.json`` beside it as ``hew template --out`` writes them, ``.obj``, or anything
trimesh reads). Each source is loaded into a :class:`ViewMesh` on glTF vertices (split where the
UVs are); the viewer shows them side by side, and the blendshape sliders deform them live by
sending a fresh GLB of the posed mesh (positions and normals change, the texture PNG is encoded
once).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hew.errors import HewError

__all__ = [
    "ViewError",
    "ViewMesh",
    "RunProgress",
    "load_source",
    "load_sources",
    "batch_rows",
    "run_progress",
    "posed_vertices",
    "vertex_normals",
    "mesh_glb",
    "Viewer",
    "serve",
]

FINISHED_MARKER = "hew_run.json"
"""``hew.run.outputs.FINISHED_MARKER`` and ``PARTIAL_SUFFIX`` below (a test keeps them equal):
not imported from there, because hew.run.outputs imports torch, seconds that ``hew view`` does not
need to open."""

PARTIAL_SUFFIX = ".partial"
"""A run being written lives in ``<out>.partial`` and is renamed to ``<out>`` at its end."""

# Part colours (RGB, 0-255): distinct, readable on the grey background.
PART_COLOURS = np.array([
    [230, 159, 0], [86, 180, 233], [0, 158, 115], [240, 228, 66], [0, 114, 178],
    [213, 94, 0], [204, 121, 167], [150, 150, 150], [120, 70, 20], [160, 220, 120],
], dtype=np.uint8)  # fmt: skip


class ViewError(HewError, ValueError):
    """A source that cannot be shown: names the path, what is wrong and what to give instead."""


@dataclasses.dataclass
class ViewMesh:
    """One source on glTF vertices (N of them, split at UV seams; ``vertex_ids`` maps each to
    the mesh's own vertex, so normals and landmarks are computed on the welded mesh).

    vertices [N,3] float32, faces [F,3] int32 (the exported triangle order, as parts.json
    indexes it), uv [N,2] float32 in glTF's convention (v down) or None, texture_png the
    albedo's PNG bytes or None, blendshapes [K,N,3] float32 offsets named by
    ``blendshape_names``, part_of_face [F] int or None, landmarks: (vertex ids [L,k] into the
    welded mesh, weights [L,k]) or None, animation: (times [T], weights [T,K]) from a glTF
    animation of the morph weights, or None; accessories: the eyes, teeth and tongue of a GLB
    hew wrote (``hew.templates.accessories.Accessory``), posed by the sliders."""

    name: str
    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    vertex_ids: np.ndarray
    uv: np.ndarray | None = None
    texture_png: bytes | None = None
    blendshape_names: list[str] = dataclasses.field(default_factory=list)
    blendshapes: np.ndarray | None = None
    part_names: list[str] = dataclasses.field(default_factory=list)
    part_of_face: np.ndarray | None = None
    landmarks: tuple[np.ndarray, np.ndarray] | None = None
    metrics: dict | None = None
    animation: tuple[np.ndarray, np.ndarray] | None = None
    run_folder: Path | None = None
    batch_row: dict | None = None  # its job's row of a hew batch summary.json
    accessories: list = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class RunProgress:
    """What a run folder shows of its progress: finished (:func:`run_finished`), its newest
    preview image, and the loss terms of its newest checkpoint (a list of per-step dicts)."""

    folder: Path
    finished: bool
    preview: Path | None
    losses: list[dict]


# ---- loading -------------------------------------------------------------------------------


def _glb_mesh(path: Path) -> dict:
    from hew.mesh.io import glb_accessor, read_glb

    try:
        gltf, blob = read_glb(path)
    except (ValueError, OSError) as exc:
        raise ViewError(f"{path}: cannot read the GLB ({exc}); give a GLB that hew or another "
                        "glTF 2.0 exporter wrote") from exc
    try:
        prim = gltf["meshes"][0]["primitives"][0]
        attr = prim["attributes"]
        vertices = glb_accessor(gltf, blob, attr["POSITION"]).astype(np.float32)
        faces = glb_accessor(gltf, blob, prim["indices"]).reshape(-1, 3).astype(np.int32)
    except (KeyError, IndexError) as exc:
        raise ViewError(f"{path}: the GLB has no indexed triangle mesh in meshes[0] "
                        f"(missing {exc}); export it with indices") from exc
    out: dict = {"vertices": vertices, "faces": faces}
    out["vertex_ids"] = (glb_accessor(gltf, blob, attr["_HEW_VERTEX"])[:, 0].astype(np.int64)
                         if "_HEW_VERTEX" in attr else np.arange(len(vertices)))
    if "TEXCOORD_0" in attr:
        out["uv"] = glb_accessor(gltf, blob, attr["TEXCOORD_0"]).astype(np.float32)
    material = (gltf.get("materials") or [{}])[prim.get("material", 0)]
    tex = material.get("pbrMetallicRoughness", {}).get("baseColorTexture")
    if tex is not None and "uv" in out:
        image = gltf["images"][gltf["textures"][tex["index"]]["source"]]
        view = gltf["bufferViews"][image["bufferView"]]
        start = view.get("byteOffset", 0)
        out["texture_png"] = bytes(blob[start:start + view["byteLength"]])
    targets = prim.get("targets") or []
    if targets:
        names = gltf["meshes"][0].get("extras", {}).get("targetNames") or \
            [f"target{k}" for k in range(len(targets))]
        out["blendshape_names"] = list(names)
        out["blendshapes"] = np.stack(
            [glb_accessor(gltf, blob, t["POSITION"]) for t in targets]).astype(np.float32)
        out["animation"] = _glb_morph_animation(gltf, blob, len(targets))
    from hew.templates.accessories import accessories_from_glb

    try:
        out["accessories"] = accessories_from_glb(gltf, blob)
    except (KeyError, IndexError, ValueError) as exc:
        raise ViewError(f"{path}: its eye / teeth nodes are damaged (missing {exc}); export "
                        "the avatar again") from exc
    return out


def _glb_morph_animation(gltf: dict, blob: bytes, num_targets: int):
    """The first glTF animation's morph-weight channel of node 0 as (times [T], weights [T,K]),
    or None. Only reads the standard glTF layout; ``hew animate`` writes it."""
    from hew.mesh.io import glb_accessor

    for anim in gltf.get("animations") or []:
        for channel in anim.get("channels", []):
            target = channel.get("target", {})
            if target.get("path") == "weights" and target.get("node", 0) == 0:
                sampler = anim["samplers"][channel["sampler"]]
                times = glb_accessor(gltf, blob, sampler["input"])[:, 0].astype(np.float64)
                weights = glb_accessor(gltf, blob, sampler["output"]).reshape(-1)
                if sampler.get("interpolation") == "CUBICSPLINE":
                    weights = weights.reshape(len(times), 3, num_targets)[:, 1]
                return times, weights.reshape(len(times), num_targets).astype(np.float32)
    return None


def _obj_mesh(path: Path) -> dict:
    from hew.mesh.io import read_obj

    data = read_obj(path)
    v, f = np.asarray(data["vertices"], np.float32), np.asarray(data["faces"], np.int64)
    out: dict = {"vertices": v, "faces": f.astype(np.int32), "vertex_ids": np.arange(len(v))}
    uv, uv_faces = data.get("uv"), data.get("uv_faces")
    if uv is not None and uv_faces is not None:
        # split at UV seams as the GLB writer does; glTF's v runs down the image
        pairs = np.stack([f.reshape(-1), np.asarray(uv_faces, np.int64).reshape(-1)], 1)
        unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
        uvs = np.asarray(uv, np.float32)[unique[:, 1]]
        out.update(vertices=v[unique[:, 0]], faces=inverse.reshape(-1, 3).astype(np.int32),
                   vertex_ids=unique[:, 0], uv=np.stack([uvs[:, 0], 1 - uvs[:, 1]], 1))
        texture = data.get("texture") or (path.parent / "albedo.png")
        if Path(texture).is_file():
            out["texture_png"] = Path(texture).read_bytes()
    return out


def _other_mesh(path: Path) -> dict:
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for foreign files
        raise ViewError(f"{path}: cannot read it as a mesh ({exc}); give a .glb, .obj, .ply, "
                        ".off or .stl file or a run folder") from exc
    v = np.asarray(mesh.vertices, np.float32)
    return {"vertices": v, "faces": np.asarray(mesh.faces, np.int32),
            "vertex_ids": np.arange(len(v))}


def _side_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (ValueError, OSError) as exc:
        raise ViewError(f"{path}: not readable JSON ({exc}); rewrite it or remove it") from exc


def _run_mesh_file(folder: Path) -> Path | None:
    for name in ("avatar.glb", "avatar.obj", "animation.glb"):  # the last: hew animate's
        if (folder / name).is_file():
            return folder / name
    return None


def resolve_run_folder(path: str | Path) -> Path:
    """The folder to read for run ``path``: ``path`` itself, or ``<path>.partial`` while the
    run is being written there."""
    path = Path(path).expanduser()
    partial = path.with_name(path.name + PARTIAL_SUFFIX)
    if not path.exists() and partial.is_dir():
        return partial
    return path


def load_source(path: str | Path) -> ViewMesh:
    """A run folder or mesh file as a :class:`ViewMesh`; ViewError says what is missing."""
    given = Path(path).expanduser()
    path = resolve_run_folder(given)
    if not path.exists():
        raise ViewError(f"no run folder or mesh file at {given}")
    folder = None
    if path.is_dir():
        folder = path
        mesh_file = _run_mesh_file(path)
        if mesh_file is None:
            raise ViewError(f"{path} holds no avatar.glb, avatar.obj or animation.glb yet; give "
                            "a finished or running hew run folder, or a mesh file")
        landmarks_file, parts_file = path / "landmarks.json", path / "parts.json"
    else:
        mesh_file = path
        stem = path.with_suffix("")
        landmarks_file = stem.with_name(stem.name + ".landmarks.json")
        parts_file = stem.with_name(stem.name + ".parts.json")
    suffix = mesh_file.suffix.lower()
    data = (_glb_mesh if suffix == ".glb" else _obj_mesh if suffix == ".obj" else _other_mesh)(
        mesh_file)
    mesh = ViewMesh(name=given.name, path=mesh_file, run_folder=folder, **data)
    if len(mesh.faces) == 0 or mesh.faces.max() >= len(mesh.vertices):
        raise ViewError(f"{mesh_file}: no triangles, or triangles index missing vertices")
    welded = int(mesh.vertex_ids.max()) + 1
    parts = _side_json(parts_file)
    if parts is not None:
        pof = np.asarray(parts.get("part_of_face", []), np.int64)
        if len(pof) != len(mesh.faces):
            raise ViewError(f"{parts_file}: part_of_face has {len(pof)} entries for "
                            f"{len(mesh.faces)} triangles in {mesh_file.name}; it belongs to "
                            "another mesh: remove it or export both again")
        mesh.part_names, mesh.part_of_face = list(parts.get("part_names", [])), pof
    lm = _side_json(landmarks_file)
    if lm is not None and "vertex_ids" in lm:
        ids, w = np.asarray(lm["vertex_ids"], np.int64), np.asarray(lm["vertex_weights"])
        if ids.size and ids.max() >= welded:
            raise ViewError(f"{landmarks_file}: vertex_ids reach {ids.max()}, past the "
                            f"{welded} vertices of {mesh_file.name}; it belongs to another mesh")
        mesh.landmarks = (ids, w)
    if folder is not None:
        mesh.metrics = _side_json(folder / "metrics.json")
    return mesh


BATCH_SUMMARY = "summary.json"
"""What marks a ``hew batch --out`` folder (hew.batch writes it last, after every job)."""

BATCH_SHOWN = ("finished", "skipped")
"""The summary statuses whose run folders hold a finished avatar ("skipped": finished by an
earlier batch)."""


def batch_rows(folder: str | Path) -> list[dict] | None:
    """The job rows of a ``hew batch`` output folder's summary.json, or None where ``folder``
    is not one (a run folder holds an avatar mesh, a batch folder a summary.json)."""
    folder = Path(folder).expanduser()
    summary = folder / BATCH_SUMMARY
    if not folder.is_dir() or not summary.is_file() or _run_mesh_file(folder) is not None:
        return None
    rows = _side_json(summary)
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "job" in r for r in rows):
        raise ViewError(f"{summary}: not a hew batch summary (a list of rows with 'job', "
                        "'status', ...); rerun hew batch, or give the run folders themselves")
    return rows


def load_sources(paths: list[str | Path]) -> tuple[list[ViewMesh], list[dict]]:
    """The sources to show for the command line's paths: a ``hew batch`` folder becomes every
    finished job's avatar (named by its job, with its summary row), the rest as
    :func:`load_source`. Returns (sources, every batch job's row, shown or not)."""
    sources: list[ViewMesh] = []
    jobs: list[dict] = []
    for path in paths:
        rows = batch_rows(path)
        if rows is None:
            sources.append(load_source(path))
            continue
        jobs += rows
        for row in rows:
            if row.get("status") not in BATCH_SHOWN:
                continue
            run = Path(path).expanduser() / str(row["job"])
            if not run.is_dir() and row.get("out"):
                run = Path(row["out"])  # the batch wrote elsewhere and the folder was moved
            mesh = load_source(run)
            mesh.name, mesh.batch_row = str(row["job"]), row
            sources.append(mesh)
        if not any(r.get("status") in BATCH_SHOWN for r in rows):
            raise ViewError(f"{path}: the batch has no finished job to show ("
                            + ", ".join(f"{r['job']}: {r.get('status')}" for r in rows)
                            + "); see its logs/ and rerun hew batch")
    return sources, jobs


BATCH_COLUMNS = (("job", "job"), ("status", "status"), ("wall_seconds", "wall s"),
                 ("chamfer_relative", "chamfer"), ("self_intersection_ratio", "self-int."))
"""The table's columns (narrow: the GUI panel is ~300 px); each head's folder has the rest."""


def batch_markdown(rows: list[dict]) -> str:
    """A batch's jobs as Markdown: counts, a table (status, wall time, main metrics) and each
    failed job's error on its own line."""
    def cell(value) -> str:
        if value is None or value == "":
            return ""
        return (f"{value:.3g}" if isinstance(value, float) else str(value)).replace("|", "/")

    counts = {s: sum(r.get("status") == s for r in rows) for s in ("finished", "skipped",
                                                                    "failed")}
    lines = [f"**{counts['finished']} finished, {counts['skipped']} finished earlier, "
             f"{counts['failed']} failed** of {len(rows)} jobs", "",
             "| " + " | ".join(t for _, t in BATCH_COLUMNS) + " |",
             "| " + " | ".join("---" for _ in BATCH_COLUMNS) + " |"]
    lines += ["| " + " | ".join(cell(r.get(k)) for k, _ in BATCH_COLUMNS) + " |" for r in rows]
    failed = [r for r in rows if r.get("status") == "failed"]
    if failed:
        lines += [""] + [f"- {r['job']}: {r.get('error') or 'failed'}" for r in failed]
    return "\n".join(lines)


def run_finished(folder: Path) -> bool:
    """Whether a run folder is finished: its ``hew_run.json`` says so, or (a run written before
    hew_run.json existed) it has none and has ``metrics.json``, written last then."""
    try:
        marker = json.loads((folder / FINISHED_MARKER).read_text())
    except FileNotFoundError:
        return (folder / "metrics.json").is_file()
    except (OSError, ValueError):
        return False  # being written
    return isinstance(marker, dict) and marker.get("status") == "finished"


def run_progress(folder: str | Path) -> RunProgress:
    """The newest preview (``previews/step_*.png``, else ``preview.png``) and the loss history
    of the newest checkpoint (``checkpoints/step_*.pt``) of a run folder."""
    folder = resolve_run_folder(folder)
    previews = sorted((folder / "previews").glob("step_*.png")) if folder.is_dir() else []
    preview = previews[-1] if previews else (folder / "preview.png"
                                             if (folder / "preview.png").is_file() else None)
    losses: list[dict] = []
    checkpoints = sorted((folder / "checkpoints").glob("step_*.pt")) if folder.is_dir() else []
    if checkpoints:
        from hew.run.outputs import OutputError, load_checkpoint

        try:
            losses = list(load_checkpoint(checkpoints[-1]).get("history", []))
        except OutputError:
            losses = []  # being replaced right now: the next refresh reads it
    return RunProgress(folder, run_finished(folder), preview, losses)


# ---- posing and the GLB sent to the client -------------------------------------------------


def posed_vertices(mesh: ViewMesh, weights: np.ndarray) -> np.ndarray:
    """Vertices [N,3] with blendshape ``weights`` [K] applied (linear blend, as glTF does)."""
    if mesh.blendshapes is None or not np.any(weights):
        return mesh.vertices
    out = mesh.vertices.copy()
    # axpy per active shape: no BLAS call, whose threads contend on a loaded machine (a
    # tensordot of one shape took 20 ms on the 2-core CPU, this loop well under 1 ms)
    for k in np.flatnonzero(weights):
        out += np.float32(weights[k]) * mesh.blendshapes[k]
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray
                   ) -> np.ndarray:
    """Area-weighted unit normals [N,3] of glTF vertices, summed over the welded mesh (the
    ``vertex_ids`` [N]) so that UV seams do not show as creases."""
    welded = int(vertex_ids.max()) + 1
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    corner = vertex_ids[faces].reshape(-1)
    n = np.stack([np.bincount(corner, np.repeat(fn[:, c], 3), welded) for c in range(3)], 1)
    n = n[vertex_ids]
    return (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)).astype(np.float32)


def mesh_glb(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, *,
             uv: np.ndarray | None = None, texture_png: bytes | None = None,
             colours: np.ndarray | None = None, parts: tuple | None = None) -> bytes:
    """A minimal GLB of one triangle mesh: positions [N,3], normals [N,3], optionally UVs [N,2]
    (glTF convention) with a base-colour PNG, or vertex colours [N,3] uint8; ``parts``
    ``(vertices, faces, normals, colours uint8)`` adds a second, vertex-coloured primitive
    (the eyes and teeth), in the same GLB so that the browser reloads both at once."""
    from hew.mesh.io import _GlbBuilder

    g = _GlbBuilder()
    attributes = {"POSITION": g.accessor(np.asarray(vertices, np.float32), "VEC3", bounds=True),
                  "NORMAL": g.accessor(np.asarray(normals, np.float32), "VEC3")}
    pbr: dict = {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
                 "roughnessFactor": 0.8}
    gltf: dict = {"asset": {"version": "2.0", "generator": "hew view"}, "scene": 0,
                  "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}]}
    if colours is not None:
        # normalised unsigned bytes: three.js reads them as sRGB-free linear colours
        attributes["COLOR_0"] = g.accessor(np.asarray(colours, np.uint8), "VEC3")
        g.accessors[-1]["normalized"] = True
    elif uv is not None and texture_png is not None:
        attributes["TEXCOORD_0"] = g.accessor(np.asarray(uv, np.float32), "VEC2")
        gltf["images"] = [{"bufferView": g.view(texture_png), "mimeType": "image/png"}]
        gltf["samplers"] = [{"magFilter": 9729, "minFilter": 9987}]
        gltf["textures"] = [{"sampler": 0, "source": 0}]
        pbr["baseColorTexture"] = {"index": 0}
    indices = g.accessor(np.asarray(faces, np.uint32).reshape(-1), "SCALAR", target=34963)
    gltf["meshes"] = [{"primitives": [{"attributes": attributes, "indices": indices,
                                       "material": 0, "mode": 4}]}]
    # one-sided: software WebGL then skips the back faces (the picture is the same: the head's
    # surface, its mouth and sockets included, is oriented outwards, towards where it is seen)
    gltf["materials"] = [{"pbrMetallicRoughness": pbr, "doubleSided": False}]
    if parts is not None:
        pv, pf, pn, pc = parts
        extra = {"POSITION": g.accessor(np.asarray(pv, np.float32), "VEC3", bounds=True),
                 "NORMAL": g.accessor(np.asarray(pn, np.float32), "VEC3"),
                 "COLOR_0": g.accessor(np.asarray(pc, np.uint8), "VEC3")}
        g.accessors[-1]["normalized"] = True
        gltf["meshes"][0]["primitives"].append(
            {"attributes": extra, "mode": 4, "material": 1,
             "indices": g.accessor(np.asarray(pf, np.uint32).reshape(-1), "SCALAR",
                                   target=34963)})
        gltf["materials"].append({"pbrMetallicRoughness": {
            "baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0,
            "roughnessFactor": 0.4}, "doubleSided": True})
    while len(g.blob) % 4:
        g.blob.append(0)
    gltf.update(bufferViews=g.views, accessors=g.accessors, buffers=[{"byteLength": len(g.blob)}])
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((4 - len(js) % 4) % 4)
    import struct

    return b"".join([struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(js) + 8 + len(g.blob)),
                     struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(g.blob), b"BIN\x00"), bytes(g.blob)])


def vertex_part_colours(mesh: ViewMesh) -> np.ndarray:
    """[N,3] uint8: each vertex coloured by the part of the last face that uses it."""
    colours = np.full((len(mesh.vertices), 3), 200, np.uint8)
    if mesh.part_of_face is not None:
        colours[mesh.faces.reshape(-1)] = PART_COLOURS[np.repeat(mesh.part_of_face, 3)
                                                       % len(PART_COLOURS)]
    return colours


def landmark_positions(mesh: ViewMesh, vertices: np.ndarray) -> np.ndarray | None:
    """[L,3] landmark positions on posed glTF ``vertices`` (weights on the welded mesh)."""
    if mesh.landmarks is None:
        return None
    welded = np.zeros((int(mesh.vertex_ids.max()) + 1, 3), np.float32)
    welded[mesh.vertex_ids] = vertices
    ids, w = mesh.landmarks
    return np.einsum("lk,lkc->lc", w, welded[ids]).astype(np.float32)


# ---- the viewer ----------------------------------------------------------------------------


def _flat_scalars(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    rows: list[tuple[str, object]] = []
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows += _flat_scalars(value, name + ".")
        elif isinstance(value, (int, float, str, bool)) or value is None:
            rows.append((name, value))
    return rows


def metrics_markdown(metrics: dict | None) -> str:
    """The run's metrics.json as a Markdown table of its scalar entries."""
    if not metrics:
        return "*no metrics.json (a bare mesh, or a run still being written)*"
    rows = [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
            for k, v in _flat_scalars(metrics)]
    return "| metric | value |\n| --- | --- |\n" + "\n".join(rows)


def _job_markdown(row: dict) -> str:
    """A batch job's state line: status, attempts, wall time, device."""
    wall = row.get("wall_seconds")
    return (f"**{row.get('status')}** ({row.get('kind', 'job')}, attempt "
            f"{row.get('attempts', 1)}"
            + (f", {wall:.1f} s" if isinstance(wall, (int, float)) else "")
            + (f" on {row['device']}" if row.get("device") else "") + ")")


def _losses_markdown(progress: RunProgress) -> str:
    state = "finished" if progress.finished else "running"
    if not progress.losses:
        return f"**{state}**: no checkpoint with losses yet"
    last = progress.losses[-1]
    terms = ", ".join(f"{k} {v:.4g}" for k, v in last.items() if isinstance(v, float))
    return f"**{state}**, step {len(progress.losses)}: {terms}"


class Viewer:
    """The viser server with every source side by side along x, a GUI folder per source
    (display mode, wireframe, landmarks, metrics, progress of a running run) and one slider per
    blendshape name shared by the sources that have it."""

    def __init__(self, sources: list[ViewMesh], host: str = "127.0.0.1", port: int = 8080,
                 refresh_seconds: float = 2.0, jobs: list[dict] | None = None) -> None:
        try:
            import viser
        except ImportError as exc:
            raise ViewError("hew view needs viser: pip install -e \".[view]\" (or "
                            "pip install viser)") from exc
        self.sources = sources
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+y")
        # viser's default image-based lighting costs 0.4-1.6 s a frame in software WebGL (the
        # 2-core CPU's headless Chromium; 17 ms without it): its directional lights suffice
        self.server.scene.configure_environment_map(None)
        self.mode = "texture"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.refresh_seconds = refresh_seconds
        self.timing = os.environ.get("HEW_VIEW_TIMING") == "1"
        self._resetting = False
        self._player: threading.Thread | None = None
        self.names = list(dict.fromkeys(n for s in sources for n in s.blendshape_names))
        self.weights = np.zeros(len(self.names), np.float32)
        self._handles: list[dict] = []
        self._place_sources()
        # a soft fill and a light at the camera, so that the face is lit from the front
        self.server.scene.configure_default_lights(cast_shadow=False)
        self.server.scene.add_light_ambient("/light/fill", intensity=1.2)
        self.server.scene.add_light_point("/light/head", intensity=2.0, decay=0.0,
                                          position=tuple(self.camera_position))
        if jobs:  # a hew batch folder: every job's state, shown or not, above the controls
            with self.server.gui.add_folder("batch"):
                self.batch_handle = self.server.gui.add_markdown(batch_markdown(jobs))
        self._build_gui()
        for i in range(len(sources)):
            self._add_source(i)
        self.update_all()
        self._watcher = threading.Thread(target=self._watch, daemon=True)
        self._watcher.start()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def _place_sources(self) -> None:
        # side by side along x with a gap of a tenth of the widest, in rows where there are
        # more than 4 (a batch's heads): a near-square grid; the camera frames them all
        lo = [s.vertices.min(0) for s in self.sources]
        hi = [s.vertices.max(0) for s in self.sources]
        width = max(float((h - low)[0]) for low, h in zip(lo, hi, strict=True))
        height = max(float((h - low)[1]) for low, h in zip(lo, hi, strict=True))
        n = len(self.sources)
        columns = n if n <= 4 else int(np.ceil(np.sqrt(n)))
        rows = -(-n // columns)
        self.offsets = []
        for k, (low, h) in enumerate(zip(lo, hi, strict=True)):
            centre = (low + h) / 2
            x, y = 1.1 * width * (k % columns), -1.1 * height * (k // columns)
            self.offsets.append(np.array([x - centre[0], y - centre[1], -centre[2]], np.float32))
        self.extent = max(float(np.max(h - low)) for low, h in zip(lo, hi, strict=True))
        x, y = 1.1 * width * columns, 1.1 * height * rows
        mid, span = (x - 1.1 * width) / 2, max(self.extent, x, y)
        mid_y = -(y - 1.1 * height) / 2
        # from the front (+z), far enough that the row fills about 3/4 of the view's height
        self.camera_fov = float(np.deg2rad(40.0))
        self.camera_look_at = np.array([mid, mid_y, 0.0])
        self.camera_position = np.array([mid, mid_y, 0.7 * span / np.tan(self.camera_fov / 2)])
        cam = self.server.initial_camera
        cam.look_at, cam.position = tuple(self.camera_look_at), tuple(self.camera_position)
        cam.fov = self.camera_fov

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.mode_handle = gui.add_dropdown("display", ("texture", "normals", "parts", "grey"),
                                            initial_value="texture")
        self.wire_handle = gui.add_checkbox("wireframe", False)
        self.landmark_handle = gui.add_checkbox("landmarks", True)
        self.mode_handle.on_update(lambda _: self.update_all(geometry=False))
        self.wire_handle.on_update(lambda _: self.update_all())
        self.landmark_handle.on_update(lambda _: self.update_all())
        self.sliders = {}
        if self.names:
            reset = gui.add_button("reset blendshapes")
            reset.on_click(lambda _: self._reset())
            self._add_animation_hook()
            with gui.add_folder("blendshapes"):
                for k, name in enumerate(self.names):
                    slider = gui.add_slider(name, 0.0, 1.0, 0.01, 0.0)
                    slider.on_update(lambda event, k=k: self.set_weight(k, event.target.value))
                    self.sliders[name] = slider

    def _add_animation_hook(self) -> None:
        """Play a glTF morph-weight animation a source carries (``hew animate``'s GLB)."""
        animated = [s for s in self.sources if s.animation is not None]
        if not animated:
            return
        times, frames = animated[0].animation
        names = animated[0].blendshape_names
        columns = [self.names.index(n) for n in names]
        self.play_handle = play = self.server.gui.add_checkbox("play animation", False)

        def player() -> None:
            start = time.perf_counter()
            while play.value and not self._stop.is_set():
                t = (time.perf_counter() - start) % max(float(times[-1]), 1e-3)
                frame = min(int(np.searchsorted(times, t)), len(times) - 1)
                self.weights[:] = 0
                self.weights[columns] = frames[frame]
                self.update_all()
                time.sleep(1 / 30)

        def start(_) -> None:
            if play.value and (self._player is None or not self._player.is_alive()):
                self._player = threading.Thread(target=player, daemon=True)
                self._player.start()

        play.on_update(start)

    def _add_source(self, i: int) -> None:
        s, gui = self.sources[i], self.server.gui
        handles: dict = {"glb_key": None}
        handles["folder"] = gui.add_folder(f"{i}: {s.name}", expand_by_default=i == 0)
        with handles["folder"]:
            if s.batch_row is not None:
                handles["job"] = gui.add_markdown(_job_markdown(s.batch_row))
            handles["metrics"] = gui.add_markdown(metrics_markdown(s.metrics))
            if s.run_folder is not None:
                progress = run_progress(s.run_folder)
                handles["progress"] = gui.add_markdown(_losses_markdown(progress))
                handles["preview"] = None
                handles["preview_path"] = None
                handles["finished"] = progress.finished
        if s.run_folder is not None:
            self._show_preview(handles, progress)  # enters the folder itself
        if s.batch_row is not None:  # a batch's head: its job's name under it
            low, high = s.vertices.min(0), s.vertices.max(0)
            under = self.offsets[i] + np.array([(low[0] + high[0]) / 2, low[1], high[2]])
            handles["label"] = self.server.scene.add_label(
                f"/label{i}", f"{s.name}: {s.batch_row.get('status')}", position=tuple(under),
                anchor="top-center")
        self._handles.append(handles)

    def _show_preview(self, handles: dict, progress: RunProgress) -> None:
        if progress.preview is None or progress.preview == handles["preview_path"]:
            return
        from hew.mesh.io import read_image

        image = read_image(progress.preview)
        if handles["preview"] is None:
            with handles["folder"]:  # also from the refresh thread: into the source's folder
                handles["preview"] = self.server.gui.add_image(image, label="newest preview")
        else:
            handles["preview"].image = image
        handles["preview_path"] = progress.preview

    def _reset(self) -> None:
        self._resetting = True  # one update for all the sliders, not one each
        try:
            for slider in self.sliders.values():
                slider.value = 0.0
        finally:
            self._resetting = False
        self.weights[:] = 0
        self.update_all()

    def set_weight(self, k: int, value: float) -> None:
        self.weights[k] = value
        if not self._resetting:
            self.update_all()

    def update_all(self, geometry: bool = True) -> None:
        """Send every source posed with the current weights in the current display mode."""
        start = time.perf_counter()
        with self._lock, self.server.atomic():  # one batch of messages per change
            for i in range(len(self.sources)):
                self._update_source(i)
        if self.timing:  # bench/view.py reads these lines
            print(f"hew view: update {(time.perf_counter() - start) * 1e3:.2f} ms",
                  file=sys.stderr, flush=True)

    def _update_source(self, i: int) -> None:
        s, h, scene = self.sources[i], self._handles[i], self.server.scene
        weights = np.array([self.weights[self.names.index(n)] for n in s.blendshape_names],
                           np.float32)
        v = posed_vertices(s, weights)
        n = vertex_normals(v, s.faces, s.vertex_ids)
        mode = self.mode_handle.value
        colours = None
        if mode == "normals":
            colours = np.round((n + 1) * 127.5).astype(np.uint8)
        elif mode == "parts":
            colours = vertex_part_colours(s)
        elif mode == "grey" or s.texture_png is None:
            colours = np.full((len(v), 3), 200, np.uint8)
        parts = None
        if s.accessories:
            parts = self._posed_accessories(i, dict(zip(s.blendshape_names, weights.tolist(),
                                                        strict=True)), mode == "normals")
        data = mesh_glb(v, s.faces, n, uv=s.uv, texture_png=s.texture_png, colours=colours,
                        parts=parts)
        position = tuple(self.offsets[i])
        self._send_head(i, data)
        if self.wire_handle.value:
            if h.get("wire") is None:
                h["wire"] = scene.add_mesh_simple(f"/source{i}/wire", v, s.faces,
                                                  color=(20, 20, 20), wireframe=True,
                                                  position=position, cast_shadow=False,
                                                  receive_shadow=False)
            else:
                h["wire"].vertices = v
        elif h.get("wire") is not None:
            h["wire"].remove()
            h["wire"] = None
        lm = landmark_positions(s, v) if self.landmark_handle.value else None
        if lm is not None:
            if h.get("landmarks") is None:
                h["landmarks"] = scene.add_point_cloud(
                    f"/source{i}/landmarks", lm, colors=(255, 30, 30),
                    point_size=0.006 * self.extent, point_shape="circle", position=position)
            else:
                h["landmarks"].points = lm
        elif h.get("landmarks") is not None:
            h["landmarks"].remove()
            h["landmarks"] = None

    HANDOFF_SECONDS = 1.0
    """How long the previous head GLB stays after the next one is sent (see ``_send_head``)."""

    def _send_head(self, i: int, data: bytes) -> None:
        """Show the head GLB ``data`` of source ``i`` without a blank frame. Viser's client
        stops drawing a GLB node as soon as its data changes and draws it again only when the
        new data is parsed (its texture decoded: tens to hundreds of ms in headless Chromium on
        the 2-core CPU), so assigning ``glb_data`` in place blanked the head on every slider
        change. Instead each pose goes to a new node (``mesh0`` / ``mesh1`` in turn), drawn
        from the moment it is parsed, and the previous node is removed ``HANDOFF_SECONDS``
        later, when the new one has been drawn (which also keeps the material's shader program
        in use, so three.js does not compile it again). A pose sent during a handoff waits for
        it to end; only the newest waits. Call with ``self._lock`` held."""
        h = self._handles[i]
        if h.get("retiring") is not None:
            h["queued"] = data
            return
        serial = h.get("serial", -1) + 1
        # no shadow maps: with them each frame took 0.7-1.1 s in software WebGL (2-core CPU,
        # headless Chromium), without them 17 ms
        node = self.server.scene.add_glb(f"/source{i}/mesh{serial % 2}", data,
                                         position=tuple(self.offsets[i]), cast_shadow=False,
                                         receive_shadow=False)
        old, h["mesh"], h["serial"], h["queued"] = h.get("mesh"), node, serial, None
        if old is None:
            return
        h["retiring"] = old
        timer = threading.Timer(self.HANDOFF_SECONDS, self._end_handoff, (i,))
        timer.daemon = True
        h["timer"] = timer
        timer.start()

    def _end_handoff(self, i: int) -> None:
        """Remove the head GLB that the newest one replaced; send the pose that waited."""
        with self._lock:
            if self._stop.is_set():
                return
            h = self._handles[i]
            with self.server.atomic():
                h["retiring"].remove()
                h["retiring"] = None
                if h.get("queued") is not None:
                    self._send_head(i, h["queued"])

    def sent_glb(self, i: int) -> bytes:
        """The newest head GLB of source ``i``: shown, or waiting for a handoff to end."""
        h = self._handles[i]
        return h["queued"] if h.get("queued") is not None else h["mesh"].glb_data

    def _posed_accessories(self, i: int, weights: dict[str, float], normals: bool) -> tuple:
        """The source's eyes, teeth and tongue as one vertex-coloured part (``mesh_glb``'s
        ``parts``), posed by the eyeLook and jawOpen sliders
        (``hew.templates.accessories.pose_accessories``)."""
        from hew.templates.accessories import pose_accessories

        s = self.sources[i]
        posed = pose_accessories(s.accessories, weights)
        offsets = np.cumsum([0] + [len(p) for p in posed])
        v = np.concatenate(posed).astype(np.float32)
        f = np.concatenate([a.faces + o for a, o in zip(s.accessories, offsets, strict=False)])
        n = vertex_normals(v, f, np.arange(len(v)))
        colours = (np.round((n + 1) * 127.5) if normals else
                   np.round(255 * np.concatenate([a.colors for a in s.accessories])))
        return v, f, n, colours.astype(np.uint8)

    def _watch(self) -> None:
        """Refresh the running runs: newest preview, losses, and the mesh once finished."""
        while not self._stop.wait(self.refresh_seconds):
            for i, s in enumerate(self.sources):
                h = self._handles[i]
                if s.run_folder is None or h.get("finished"):
                    continue
                try:
                    progress = run_progress(Path(str(s.run_folder).removesuffix(PARTIAL_SUFFIX)))
                    h["progress"].content = _losses_markdown(progress)
                    self._show_preview(h, progress)
                except (OSError, ValueError):
                    continue  # a file half written or being moved: the next refresh reads it
                if progress.finished:
                    try:
                        fresh = load_source(progress.folder)
                    except ViewError:
                        continue  # the files are being moved: the next refresh reads them
                    h["finished"] = True
                    h["metrics"].content = metrics_markdown(fresh.metrics)
                    if set(fresh.blendshape_names) <= set(self.names):  # the sliders fit it
                        fresh.name = s.name
                        self.sources[i] = fresh
                        self.update_all()

    def stop(self) -> None:
        self._stop.set()
        for h in self._handles:
            if h.get("timer") is not None:
                h["timer"].cancel()
        for thread in (self._player, self._watcher):  # no update after the server is gone
            if thread is not None:
                thread.join(timeout=5)
        self.server.stop()


def serve(paths: list[str | Path], host: str = "127.0.0.1", port: int = 8080) -> int:
    """``hew view`` as one function: load ``paths`` (run folders, batch folders, mesh files),
    serve them until Ctrl-C (130, the shell's code for it, without a traceback). Says where on
    stdout, and warns on stderr when ``host`` shares the avatars beyond this machine."""
    sources, jobs = load_sources(paths)  # a hew batch folder: its finished jobs
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"hew view: warning: serving on {host}: anyone who can reach this machine "
              "can see these avatars", file=sys.stderr)
    viewer = Viewer(sources, host=host, port=port, jobs=jobs)
    taken = "" if viewer.server.get_port() == port else f"; port {port} was taken"
    try:  # the URL is printed inside: a Ctrl-C right after it must still stop the server
        print(f"hew view: {viewer.url} (Ctrl-C to stop{taken})", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return 130
    finally:
        viewer.stop()
