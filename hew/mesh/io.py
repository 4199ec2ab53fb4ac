"""Files in and out: OBJ + MTL + texture image, GLB (glTF 2.0: UVs, texture, morph targets,
skin, an optional animation of the morph weights and joint rotations), ``landmarks.json`` and
``parts.json``.

Images are written with OpenImageIO. GLB is written directly (the format is small): one mesh
primitive whose vertices are the template's vertices split where a vertex has several UVs (glTF
attributes are per vertex); the application attribute ``_HEW_VERTEX`` gives each glTF vertex's
template vertex, so the split can be undone. Files pass the Khronos glTF validator with no
errors (``tests/mesh/test_io.py`` runs it when node is present; ``.ci/run`` installs it).
"""

from __future__ import annotations

import dataclasses
import io
import json
import struct
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hew.errors import HewError

if TYPE_CHECKING:  # hew.templates imports this module's readers; no import cycle at run time
    from hew.templates.base import HeadTemplate

__all__ = [
    "input_file",
    "read_image",
    "read_obj",
    "read_glb",
    "read_glb_template",
    "GlbAnimation",
    "write_image",
    "write_obj",
    "write_glb",
    "write_landmarks_json",
    "write_parts_json",
    "export_template",
]


class ExportError(HewError, ValueError):
    """A template that cannot be written as asked."""


# ----------------------------------------------------------------------------------------------
# Images


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write ``image [H,W,C]`` (uint8, or float in [0,1]) with OpenImageIO (format from the
    suffix: .png, .jpg, .exr, ...). Row 0 is the top of the image."""
    import OpenImageIO as oiio

    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 2, 3, 4):
        raise ExportError(f"image must be [H,W,C] with C in 1..4, got {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.round(np.asarray(img, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
    h, w, c = img.shape
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise ExportError(f"OpenImageIO cannot write {path}: {oiio.geterror()}")
    try:
        if not out.open(str(path), oiio.ImageSpec(w, h, c, oiio.UINT8)):
            raise ExportError(f"cannot open {path} for writing: {out.geterror()}")
        if not out.write_image(np.ascontiguousarray(img)):
            raise ExportError(f"cannot write {path}: {out.geterror()}")
    finally:
        out.close()


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as ``[H,W,C]`` uint8 (row 0 at the top)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise FileNotFoundError(f"cannot read image {path}: {buf.geterror()}")
    return buf.get_pixels(oiio.UINT8)


def _png_bytes(image: np.ndarray) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "texture.png"
        write_image(p, image)
        return p.read_bytes()


# ----------------------------------------------------------------------------------------------
# OBJ


def write_obj(
    template: HeadTemplate,
    path: str | Path,
    *,
    vertices: np.ndarray | None = None,
    texture_name: str | None = None,
) -> list[Path]:
    """Write ``path`` (.obj), a .mtl beside it and the texture as PNG when the material has one.

    UVs are written per corner (``f v/vt``) with 17 significant digits, so they read back
    bit-exactly. Returns the written paths.
    """
    path = Path(path)
    v = template.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    if v.shape != template.vertices.shape:
        raise ExportError(f"vertices must be {template.vertices.shape}, got {v.shape}")
    mtl_path = path.with_suffix(".mtl")
    written = [path, mtl_path]
    mat = template.material
    lines = [
        f"newmtl {mat.name}",
        "Ka 0 0 0",
        "Kd {:.6g} {:.6g} {:.6g}".format(*mat.base_color[:3]),
    ]
    lines += ["Ks 0 0 0", f"d {mat.base_color[3]:.6g}", "illum 1"]
    if mat.texture is not None and template.uv is not None:
        tex_name = texture_name or f"{path.stem}_albedo.png"
        write_image(path.with_name(tex_name), mat.texture)
        written.append(path.with_name(tex_name))
        lines.append(f"map_Kd {tex_name}")
    mtl_path.write_text("\n".join(lines) + "\n")

    with open(path, "w") as fh:
        fh.write(
            f"# hew template {template.name}: {len(v)} vertices, {len(template.faces)} triangles\n"
        )
        fh.write(f"mtllib {mtl_path.name}\n")
        np.savetxt(fh, v, fmt="v %.17g %.17g %.17g")
        f1 = template.faces.astype(np.int64) + 1
        if template.uv is not None:
            np.savetxt(fh, template.uv, fmt="vt %.17g %.17g")
            t1 = template.uv_faces.astype(np.int64) + 1
            fh.write(f"usemtl {mat.name}\n")
            corners = np.stack([f1, t1], axis=2).reshape(-1, 6)
            np.savetxt(fh, corners, fmt="f %d/%d %d/%d %d/%d")
        else:
            fh.write(f"usemtl {mat.name}\n")
            np.savetxt(fh, f1, fmt="f %d %d %d")
    return written


def input_file(path: str | Path, what: str) -> Path:
    """``path`` as a Path to an existing file, else FileNotFoundError (a message the CLI shows)
    naming ``what`` was expected there; a directory (``x.obj/``) is not a file."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise FileNotFoundError(f"{path} is a directory, not a {what}: give the file itself")
    if not path.exists():
        raise FileNotFoundError(f"no {what} at {path}")
    return path


def _obj_text(path: Path) -> str:
    """An OBJ or MTL file's text: a UTF-8 byte-order mark dropped, and Latin-1 where the file is
    not UTF-8 (exporters write comments and material names in the local code page)."""
    data = input_file(path, "mesh file").read_bytes()
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def read_obj(path: str | Path) -> dict:
    """Read an OBJ keeping its vertex order and per-corner UVs (polygons fan-triangulated).

    Returns {"vertices" [V,3], "faces" [F,3] int64, "uv" [U,2] or None, "uv_faces" [F,3] or None,
    "texture" path of the first ``map_Kd`` or None}. Tolerant as trimesh's reader is (a UTF-8
    byte-order mark, Latin-1 text, tabs or runs of spaces between fields, ``f v``, ``v/vt``,
    ``v//vn``, ``v/vt/vn`` corners, negative indices relative to the last element read);
    a malformed line raises ``MeshError`` naming the file and its 1-based line number, with the
    OBJ's own 1-based indices.
    """
    from hew.mesh.validate import MeshError

    path = Path(path)
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[list[int]] = []  # 0-based; out of range ones are reported after reading
    uv_faces: list[list[int]] = []
    face_line: list[int] = []  # 1-based line of each triangle, for the range check's message
    mtllibs: list[str] = []
    missing_uv = False
    lines = _obj_text(path).splitlines()
    for lineno, line in enumerate(lines, 1):
        fields = line.split()
        if not fields:
            continue
        key = fields[0]
        if key == "v" or key == "vt":
            try:
                if key == "v":
                    verts.append([float(fields[1]), float(fields[2]), float(fields[3])])
                else:  # "vt u [v [w]]"
                    uvs.append([float(fields[1]), float(fields[2]) if len(fields) > 2 else 0.0])
            except (IndexError, ValueError):
                need = "3 numbers (x y z)" if key == "v" else "1 or 2 numbers (u v)"
                raise MeshError(f"{path}:{lineno}: a {key!r} line needs {need}, got "
                                f"{line.strip()!r}") from None
        elif key == "f":
            if len(fields) < 4:
                raise MeshError(f"{path}:{lineno}: a face needs at least 3 corners, got "
                                f"{line.strip()!r}")
            vi, ti = [], []
            try:
                for c in fields[1:]:
                    parts = c.split("/")
                    a = int(parts[0])  # 1-based, or negative: relative to the last vertex read
                    vi.append(a - 1 if a > 0 else (len(verts) + a if a < 0 else -(1 << 62)))
                    if len(parts) > 1 and parts[1]:
                        b = int(parts[1])
                        ti.append(b - 1 if b > 0 else (len(uvs) + b if b < 0 else -(1 << 62)))
            except ValueError:
                raise MeshError(f"{path}:{lineno}: face corners are 'v', 'v/vt', 'v//vn' or "
                                f"'v/vt/vn' integer indices, got {line.strip()!r}") from None
            if len(ti) != len(vi):
                missing_uv = True
            for k in range(1, len(vi) - 1):
                faces.append([vi[0], vi[k], vi[k + 1]])
                face_line.append(lineno)
                if len(ti) == len(vi):
                    uv_faces.append([ti[0], ti[k], ti[k + 1]])
        elif key == "mtllib" and len(fields) > 1:
            mtllibs.append(line.split(None, 1)[1].strip())
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    checks = [(f, len(verts), "vertex", "vertices")]
    if uv_faces and len(uv_faces) == len(faces):
        checks.append((np.asarray(uv_faces, dtype=np.int64), len(uvs), "texture coordinate",
                       "texture coordinates"))
    for idx, count, what, plural in checks:
        bad = np.flatnonzero(((idx < 0) | (idx >= count)).any(axis=1))
        if len(bad):
            lineno = face_line[bad[0]]
            raise MeshError(
                f"{path}:{lineno}: the face {lines[lineno - 1].strip()!r} refers to a {what} "
                f"that does not exist: the file has {count} {plural} (OBJ indices start at 1; "
                f"negative ones count back from the last {what} before the face; "
                f"{len(bad)} triangle{'s' if len(bad) != 1 else ''} affected)")
    texture = None
    for lib in mtllibs:
        mtl = path.with_name(lib)
        if mtl.is_file():
            for line in _obj_text(mtl).splitlines():
                if line.strip().startswith("map_Kd") and len(line.split()) > 1:
                    texture = path.with_name(line.split(None, 1)[1].strip())
                    break
    has_uv = bool(uvs) and not missing_uv and len(uv_faces) == len(faces)
    return {
        "vertices": np.asarray(verts, dtype=np.float64).reshape(-1, 3),
        "faces": f,
        "uv": np.asarray(uvs, dtype=np.float64).reshape(-1, 2) if has_uv else None,
        "uv_faces": np.asarray(uv_faces, dtype=np.int64).reshape(-1, 3) if has_uv else None,
        "texture": texture,
    }


# ----------------------------------------------------------------------------------------------
# JSON side files


def write_landmarks_json(
    template: HeadTemplate, path: str | Path, vertices: np.ndarray | None = None
) -> Path:
    """``landmarks.json``: MediaPipe ids, face + barycentric, the equivalent vertex weights and
    the positions on ``vertices`` (default the template's)."""
    lm = template.landmarks
    if lm is None:
        raise ExportError(f"template {template.name!r} has no landmarks")
    v = template.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    idx, w = lm.vertex_weights(template.faces)
    data = {
        "template": template.name,
        "convention": "MediaPipe Face Mesh landmark ids; faces and barycentric index the exported "
        "mesh's triangles (OBJ face order); faces -1 are centroids of centroid_of[id]",
        "units": template.units,
        **lm.to_json(),
        "vertex_ids": idx.tolist(),
        "vertex_weights": w.tolist(),
        "positions": lm.positions(v, template.faces).tolist(),
    }
    Path(path).write_text(json.dumps(data))
    return Path(path)


def write_parts_json(template: HeadTemplate, path: str | Path) -> Path:
    """``parts.json``: part names, the part of each face, and the vertex mirror map."""
    if template.part_of_face is None:
        raise ExportError(f"template {template.name!r} has no part labels")
    counts = np.bincount(template.part_of_face, minlength=len(template.part_names))
    data = {
        "template": template.name,
        "part_names": template.part_names,
        "part_of_face": template.part_of_face.tolist(),
        "faces_per_part": {n: int(c) for n, c in zip(template.part_names, counts, strict=True)},
        "mirror": None if template.mirror is None else template.mirror.tolist(),
    }
    Path(path).write_text(json.dumps(data))
    return Path(path)


# ----------------------------------------------------------------------------------------------
# GLB


def _split_by_uv(template: HeadTemplate) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """glTF vertices: ``(template_vertex [N], triangles [F,3] into them, uv [N,2] | None)``."""
    faces = template.faces.astype(np.int64)
    if template.uv is None:
        return np.arange(len(template.vertices)), faces, None
    pairs = np.stack([faces.reshape(-1), template.uv_faces.reshape(-1).astype(np.int64)], 1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return unique[:, 0], inverse.reshape(-1, 3), template.uv[unique[:, 1]]


class _GlbBuilder:
    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        entry = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            entry["target"] = target
        self.blob.extend(data)
        self.views.append(entry)
        return len(self.views) - 1

    def accessor(
        self, array: np.ndarray, kind: str, *, target: int | None = 34962, bounds: bool = False
    ) -> int:
        component = {np.float32: 5126, np.uint32: 5125, np.uint16: 5123, np.uint8: 5121}[
            array.dtype.type
        ]
        view = self.view(np.ascontiguousarray(array).tobytes(), target)
        entry = {
            "bufferView": view,
            "componentType": component,
            "count": int(array.shape[0]),
            "type": kind,
        }
        if bounds:
            flat = array.reshape(len(array), -1)
            entry["min"] = [float(x) for x in flat.min(0)]
            entry["max"] = [float(x) for x in flat.max(0)]
        self.accessors.append(entry)
        return len(self.accessors) - 1


@dataclasses.dataclass
class GlbAnimation:
    """One glTF animation: ``times [T]`` seconds (strictly increasing), morph-target
    ``weights [T, K]`` for the targets ``names [K]`` (targets not named stay at 0), and
    optionally ``rotations [T, 4]`` unit quaternions (x, y, z, w, glTF's order) of the skin
    joint ``joint`` in its parent's frame (hew's joints rest unrotated), and ``eyes [T, 4]``
    eye angles in radians (left yaw, pitch, right yaw, pitch) that turn the eye accessories
    instead of the eyeLook weights (``hew.templates.accessories``). Keys are linear."""

    times: np.ndarray
    names: list[str]
    weights: np.ndarray
    rotations: np.ndarray | None = None
    joint: str = "head"
    name: str = "animation"
    eyes: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, np.float64)
        self.weights = np.asarray(self.weights, np.float64)
        t = len(self.times)
        if self.times.ndim != 1 or t == 0 or np.any(np.diff(self.times) <= 0):
            raise ExportError("animation times must be [T], T >= 1, strictly increasing")
        if self.weights.shape != (t, len(self.names)):
            raise ExportError(f"animation weights must be [{t}, {len(self.names)}] (times x "
                              f"names), got {list(self.weights.shape)}")
        if self.rotations is not None:
            self.rotations = np.asarray(self.rotations, np.float64)
            if self.rotations.shape != (t, 4):
                raise ExportError(f"animation rotations must be [{t}, 4], got "
                                  f"{list(self.rotations.shape)}")
        if self.eyes is not None:
            self.eyes = np.asarray(self.eyes, np.float64)
            if self.eyes.shape != (t, 4):
                raise ExportError(f"animation eyes must be [{t}, 4] (left yaw, pitch, right "
                                  f"yaw, pitch), got {list(self.eyes.shape)}")


def write_glb(
    template: HeadTemplate,
    path: str | Path,
    *,
    vertices: np.ndarray | None = None,
    blendshapes: dict[str, np.ndarray] | None = None,
    include_skin: bool = True,
    morph_weights: dict[str, float] | None = None,
    animation: GlbAnimation | None = None,
) -> Path:
    """Write a GLB: the mesh (positions, normals, UVs, ``_HEW_VERTEX``), the albedo texture, the
    blendshapes as morph targets (names in ``mesh.extras.targetNames``; ``blendshapes``
    overrides the template's, e.g. offsets transferred to an avatar) and the skin when present.
    ``morph_weights`` sets the default weights of named targets (0 otherwise); ``animation``
    adds a glTF animation of the morph weights (and a joint's rotation). The template's
    accessories (eyes, teeth, tongue) become meshes of their own on nodes under the head joint,
    turned by the animation (``hew.templates.accessories.add_accessories_glb``)."""
    import trimesh

    path = Path(path)
    v = template.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    if v.shape != template.vertices.shape:
        raise ExportError(f"vertices must be {template.vertices.shape}, got {v.shape}")
    shapes = template.blendshapes if blendshapes is None else blendshapes
    src, tris, uv = _split_by_uv(template)
    normals = trimesh.Trimesh(v, template.faces, process=False).vertex_normals[src]
    g = _GlbBuilder()
    attributes = {
        "POSITION": g.accessor(v[src].astype(np.float32), "VEC3", bounds=True),
        "NORMAL": g.accessor(np.asarray(normals, dtype=np.float32), "VEC3"),
        # glTF v runs down the image; our uv (OBJ convention) runs up.
        **({} if uv is None else {"TEXCOORD_0": g.accessor(
            np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1).astype(np.float32), "VEC2")}),
        "_HEW_VERTEX": g.accessor(src.astype(np.float32), "SCALAR"),
    }  # fmt: skip
    primitive: dict = {
        "attributes": attributes,
        "indices": g.accessor(tris.reshape(-1).astype(np.uint32), "SCALAR", target=34963),
        "mode": 4,
    }
    gltf: dict = {
        "asset": {"version": "2.0", "generator": "hew"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": template.name, "mesh": 0}],
    }
    mesh: dict = {"name": template.name, "primitives": [primitive]}
    if shapes:
        names = list(shapes)
        targets = []
        for name in names:
            off = np.asarray(shapes[name], dtype=np.float64)
            if off.shape != v.shape:
                raise ExportError(f"blendshape {name!r} must be {v.shape}, got {off.shape}")
            targets.append(
                {"POSITION": g.accessor(off[src].astype(np.float32), "VEC3", bounds=True)}
            )
        primitive["targets"] = targets
        weights = morph_weights or {}
        unknown = [k for k in weights if k not in shapes]
        if unknown:
            raise ExportError(f"morph_weights names unknown blendshapes {unknown}")
        mesh["weights"] = [float(weights.get(n, 0.0)) for n in names]
        mesh["extras"] = {"targetNames": names}

    mat = template.material
    material: dict = {
        "name": mat.name,
        "pbrMetallicRoughness": {
            "baseColorFactor": [float(c) for c in mat.base_color],
            "metallicFactor": float(mat.metallic),
            "roughnessFactor": float(mat.roughness),
        },
        "doubleSided": False,
    }
    if mat.texture is not None and uv is not None:
        image_view = g.view(_png_bytes(mat.texture))
        gltf["images"] = [{"bufferView": image_view, "mimeType": "image/png"}]
        gltf["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}]
        gltf["textures"] = [{"sampler": 0, "source": 0}]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
    gltf["materials"] = [material]
    primitive["material"] = 0

    skin = template.skin if include_skin else None
    if skin is not None:
        # Merge repeated joints of a vertex (glTF forbids duplicates), keep the four largest.
        nj = len(skin.joint_names)
        dense = np.zeros((len(src), nj))
        rows = np.repeat(np.arange(len(src))[:, None], skin.vertex_joints.shape[1], 1)
        np.add.at(dense, (rows, skin.vertex_joints[src]), np.maximum(skin.vertex_weights[src], 0))
        if nj < 4:
            dense = np.pad(dense, ((0, 0), (0, 4 - nj)))
        joints = np.argsort(-dense, axis=1, kind="stable")[:, :4]
        weights = np.take_along_axis(dense, joints, 1)
        if np.any(weights.sum(1) <= 0):
            raise ExportError("skin: some vertices have no positive joint weight")
        weights = weights / weights.sum(1, keepdims=True)
        # argsort gives distinct joints per vertex; zero-weight slots point at joint 0 (the
        # validator's convention for unused influences).
        joints = np.where((joints < nj) & (weights > 0), joints, 0)
        w32 = weights.astype(np.float32)
        w32[:, 0] += np.float32(1.0) - w32.sum(1)  # sum to 1 in float32 as the validator checks
        jtype = np.uint8 if len(skin.joint_names) < 256 else np.uint16
        attributes["JOINTS_0"] = g.accessor(joints.astype(jtype), "VEC4")
        attributes["WEIGHTS_0"] = g.accessor(w32, "VEC4")
        first_joint = len(gltf["nodes"])
        for j, name in enumerate(skin.joint_names):
            parent = int(skin.parents[j])
            local = skin.joint_positions[j] - (skin.joint_positions[parent] if parent >= 0 else 0.0)
            gltf["nodes"].append({"name": name, "translation": [float(x) for x in local]})
        for j in range(len(skin.joint_names)):
            children = [first_joint + c for c in np.flatnonzero(skin.parents == j).tolist()]
            if children:
                gltf["nodes"][first_joint + j]["children"] = children
        roots = [first_joint + j for j in np.flatnonzero(skin.parents < 0).tolist()]
        gltf["scenes"][0]["nodes"] += roots
        inverse_bind = np.tile(np.eye(4, dtype=np.float32), (len(skin.joint_names), 1, 1))
        inverse_bind[:, :3, 3] = -skin.joint_positions  # rest pose: joints translated, unrotated
        # glTF matrices are column-major
        ibm = g.accessor(np.transpose(inverse_bind, (0, 2, 1)).reshape(-1, 16), "MAT4", target=None)
        gltf["skins"] = [
            {"joints": list(range(first_joint, first_joint + len(skin.joint_names))),
             "inverseBindMatrices": ibm, "skeleton": roots[0]}
        ]  # fmt: skip
        gltf["nodes"][0]["skin"] = 0

    gltf["meshes"] = [mesh]
    accessory_nodes = []
    if template.accessories:
        from hew.templates.accessories import add_accessories_glb

        accessory_nodes = add_accessories_glb(g, gltf, template.accessories, skin)
    if animation is not None:
        gltf["animations"] = [_animation_json(g, gltf, mesh, animation, skin)]
        if accessory_nodes:
            from hew.templates.accessories import accessory_animation_glb

            accessory_animation_glb(g, gltf["animations"][0], template.accessories,
                                    accessory_nodes, animation.names, animation.weights,
                                    animation.eyes)
    gltf["bufferViews"] = g.views
    gltf["accessors"] = g.accessors
    while len(g.blob) % 4:
        g.blob.append(0)
    gltf["buffers"] = [{"byteLength": len(g.blob)}]
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((4 - len(js) % 4) % 4)
    total = 12 + 8 + len(js) + 8 + len(g.blob)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, total))
        fh.write(struct.pack("<I4s", len(js), b"JSON") + js)
        fh.write(struct.pack("<I4s", len(g.blob), b"BIN\x00") + bytes(g.blob))
    return path


def _animation_json(g: _GlbBuilder, gltf: dict, mesh: dict, anim: GlbAnimation, skin) -> dict:
    """The glTF animation object of ``anim`` (its accessors added to ``g``): one sampler and
    channel for the mesh node's morph weights, one for the joint's rotation."""
    names = mesh.get("extras", {}).get("targetNames", [])
    unknown = [n for n in anim.names if n not in names]
    if unknown:
        raise ExportError(f"the animation drives morph targets the mesh lacks: {unknown}")
    times = g.accessor(anim.times.astype(np.float32), "SCALAR", target=None, bounds=True)
    # glTF wants the weights of every target at each key, in the mesh's target order.
    full = np.zeros((len(anim.times), len(names)), np.float32)
    full[:, [names.index(n) for n in anim.names]] = anim.weights
    samplers = [{"input": times, "output": g.accessor(full.reshape(-1), "SCALAR", target=None),
                 "interpolation": "LINEAR"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
    if anim.rotations is not None:
        if skin is None or anim.joint not in skin.joint_names:
            raise ExportError(f"the animation turns the joint {anim.joint!r}, which the mesh's "
                              "skin lacks (export with the skin, or drop the rotations)")
        q = anim.rotations / np.linalg.norm(anim.rotations, axis=1, keepdims=True)
        samplers.append({"input": times, "output": g.accessor(q.astype(np.float32), "VEC4",
                                                              target=None),
                         "interpolation": "LINEAR"})
        node = 1 + skin.joint_names.index(anim.joint)  # joints follow the mesh node
        channels.append({"sampler": 1, "target": {"node": node, "path": "rotation"}})
    return {"name": anim.name, "samplers": samplers, "channels": channels}


def read_glb(path: str | Path) -> tuple[dict, bytes]:
    """The JSON chunk and binary chunk of a GLB file (for tests and inspection)."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2 or total != len(data):
        raise ValueError(f"{path}: not a glTF 2.0 binary file")
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    gltf = json.loads(data[20 : 20 + jlen])
    off = 20 + jlen
    blen, _ = struct.unpack_from("<I4s", data, off)
    return gltf, data[off + 8 : off + 8 + blen]


def glb_accessor(gltf: dict, blob: bytes, index: int) -> np.ndarray:
    """Accessor ``index`` of a GLB as a numpy array [count, components]."""
    acc = gltf["accessors"][index]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}[
        acc["componentType"]
    ]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    arr = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width, offset=start)
    return arr.reshape(acc["count"], width)


def read_glb_template(path: str | Path, name: str | None = None) -> HeadTemplate:
    """A GLB that :func:`write_glb` wrote, back as a HeadTemplate in the template's vertex order
    (through ``_HEW_VERTEX``): vertices, faces, UVs, the texture, the morph targets as
    blendshapes and the skin; landmarks and parts are not in a GLB. Values are float32 as
    stored. Raises ExportError for a GLB hew did not write."""
    from PIL import Image

    from hew.templates.base import HeadTemplate, Material, Skin

    path = input_file(path, "GLB file")
    try:
        gltf, blob = read_glb(path)
        prim = gltf["meshes"][0]["primitives"][0]
    except (ValueError, KeyError, IndexError, struct.error) as exc:
        raise ExportError(f"{path}: not a GLB file with a mesh ({exc})") from exc
    attrs = prim["attributes"]
    if "_HEW_VERTEX" not in attrs:
        raise ExportError(f"{path}: not a GLB written by hew (no _HEW_VERTEX attribute); give "
                          "the avatar.glb of a hew run or a GLB from hew template --out")
    acc = lambda i: glb_accessor(gltf, blob, i)  # noqa: E731
    src = acc(attrs["_HEW_VERTEX"])[:, 0].astype(np.int64)
    tris = acc(prim["indices"]).reshape(-1, 3).astype(np.int64)
    num = int(src.max()) + 1

    def welded(a: np.ndarray) -> np.ndarray:  # glTF vertices -> template vertices
        out = np.zeros((num, a.shape[1]), np.float64)
        out[src] = a
        return out

    uv = uv_faces = None
    if "TEXCOORD_0" in attrs:
        t = acc(attrs["TEXCOORD_0"]).astype(np.float64)
        uv, uv_faces = np.stack([t[:, 0], 1.0 - t[:, 1]], 1), tris
    names = gltf["meshes"][0].get("extras", {}).get("targetNames", [])
    shapes = {n: welded(acc(tg["POSITION"])) for n, tg in
              zip(names, prim.get("targets", []), strict=True)}
    mat = gltf["materials"][prim["material"]] if "material" in prim else {}
    pbr = mat.get("pbrMetallicRoughness", {})
    texture = None
    if "baseColorTexture" in pbr and gltf.get("images"):
        view = gltf["bufferViews"][gltf["images"][0]["bufferView"]]
        start = view.get("byteOffset", 0)
        png = io.BytesIO(blob[start:start + view["byteLength"]])
        texture = np.array(Image.open(png).convert("RGB"))  # writable
    material = Material(mat.get("name", "skin"),
                        tuple(pbr.get("baseColorFactor", (1.0, 1.0, 1.0, 1.0))), texture,
                        roughness=pbr.get("roughnessFactor", 0.8),
                        metallic=pbr.get("metallicFactor", 0.0))
    skin = None
    if gltf.get("skins") and "JOINTS_0" in attrs:
        joints = gltf["skins"][0]["joints"]
        nodes = gltf["nodes"]
        parents = np.full(len(joints), -1)
        for j, node in enumerate(joints):
            for child in nodes[node].get("children", []):
                if child in joints:  # the head joint also carries the accessories' nodes
                    parents[joints.index(child)] = j
        positions = np.zeros((len(joints), 3))
        for j, node in enumerate(joints):  # parents come first (write_glb's order)
            local = np.asarray(nodes[node].get("translation", [0.0, 0.0, 0.0]), np.float64)
            positions[j] = local + (positions[parents[j]] if parents[j] >= 0 else 0.0)
        # the copies of a split vertex carry the same joints and weights: any one will do
        skin = Skin([nodes[n].get("name", f"joint{j}") for j, n in enumerate(joints)], parents,
                    positions, welded(acc(attrs["JOINTS_0"]).astype(np.float64)).astype(np.int64),
                    welded(acc(attrs["WEIGHTS_0"])))
    from hew.templates.accessories import accessories_from_glb

    return HeadTemplate(name or gltf["nodes"][0].get("name", path.stem),
                        welded(acc(attrs["POSITION"])), src[tris], uv=uv, uv_faces=uv_faces,
                        blendshapes=shapes, skin=skin, material=material,
                        accessories=accessories_from_glb(gltf, blob))


# ----------------------------------------------------------------------------------------------


def export_template(
    template: HeadTemplate,
    path: str | Path,
    *,
    vertices: np.ndarray | None = None,
    blendshapes: dict[str, np.ndarray] | None = None,
) -> list[Path]:
    """Export by suffix (.obj: OBJ + MTL + PNG; .glb), with ``landmarks.json`` and
    ``parts.json`` beside it when the template has them (named ``<stem>.landmarks.json`` and
    ``<stem>.parts.json``). Returns the written paths."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        written = write_obj(template, path, vertices=vertices)
    elif suffix == ".glb":
        written = [write_glb(template, path, vertices=vertices, blendshapes=blendshapes)]
    else:
        raise ExportError(f"{path}: export to .obj or .glb")
    if template.landmarks is not None:
        written.append(
            write_landmarks_json(template, path.with_name(f"{path.stem}.landmarks.json"), vertices)
        )
    if template.part_of_face is not None:
        written.append(write_parts_json(template, path.with_name(f"{path.stem}.parts.json")))
    return written
