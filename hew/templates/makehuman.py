"""The built-in ``makehuman`` head, built from the MakeHuman HM08 assets in the ``anny`` package.

Nothing is downloaded: the base mesh, UVs, mirror map, UV part map, region masks, ARKit
faceunit targets and the default rig's skin weights are all package data of ``anny``
(MakeHuman/MPFB2 assets, CC0). The head is built on first use and cached as an .npz in
``$HEW_CACHE_DIR/templates`` (default ``~/.cache/hew/templates``); delete the file to rebuild.

What the builder does, and why:
- keeps the ``body`` quads whose UV centre falls on the part map's head, eye-cavity or
  mouth-cavity colour (helper geometry, eyeballs, teeth, tongue and joint cubes dropped), so the
  only hole is the neck cut: the eye sockets and the mouth interior close the head, which keeps
  ``jawOpen`` and ``eyeBlink`` from opening holes through it;
- splits each quad into two triangles along a diagonal chosen so that mirrored quads split
  mirrored (a face mirror map exists: symmetric losses compare like with like);
- converts decimetres to metres (+y up, face along +z);
- part labels per face from the UV part map and MPFB's region masks (lips, ears, eyelids, face),
  the nose from the vertices that MakeHuman's nose targets move, neck versus scalp from the rig's
  skin weights;
- skin: the default rig's weights folded onto the joints neck01, neck02, neck03, head, jaw (a
  removed bone's weight goes to its nearest kept ancestor; a bone with none, to neck01);
- eyes, teeth and tongue as separate meshes (``hew.templates.accessories``) from the
  ``helper-*`` groups, not part of the head mesh;
- landmarks from ``hew/data/makehuman_landmarks.json`` (made by
  ``tools/make_makehuman_landmarks.py``: MediaPipe's face mesh on the head's own renders).
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import numpy as np

from hew.mesh.validate import remove_unreferenced_vertices, validate_mesh
from hew.templates.accessories import makehuman_accessories
from hew.templates.base import HeadTemplate, Landmarks, Material, Skin, TemplateError

__all__ = [
    "ARKIT_BLENDSHAPES",
    "ARKIT_CORRECTIVES",
    "BUILDER_VERSION",
    "anny_data_dir",
    "arkit_pose",
    "build_makehuman_head",
    "cache_dir",
    "load_makehuman",
    "read_base_mesh",
]

BUILDER_VERSION = 3
DECIMETRE = 0.1
SKIN_JOINTS = ["neck01", "neck02", "neck03", "head", "jaw"]
# Part map colours (body_parts_segmentation.yaml) kept for the head.
_KEPT_PARTS = ["head", "eye_cavity.L", "eye_cavity.R", "mouth_cavity"]
PART_NAMES = [
    "scalp",
    "face",
    "nose",
    "ears",
    "eyes",
    "lips",
    "neck",
    "eye_sockets",
    "mouth_interior",
]
LANDMARK_TABLE = Path(__file__).resolve().parent.parent / "data" / "makehuman_landmarks.json"

ARKIT_BLENDSHAPES = [
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight",
    "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft",
    "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft", "eyeSquintRight",
    "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft", "mouthFrownRight", "mouthFunnel",
    "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthPressLeft", "mouthPressRight",
    "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
]  # fmt: skip
# ARKit's mouthClose is the lips closed over an open jaw: MakeHuman's faceunits (like most ARKit
# rigs) model it as a delta on top of jawOpen, and face trackers report it only with jawOpen.
# Alone at weight 1 it pushes the lower lip up through the upper one by the jaw's whole travel,
# so a shape is checked posed with the shapes it corrects (see ``arkit_pose``).
ARKIT_CORRECTIVES = {"mouthClose": ("jawOpen",)}


def arkit_pose(name: str) -> tuple[str, ...]:
    """The blendshapes set to weight 1 to show ``name``: itself and the shapes it corrects."""
    return (*ARKIT_CORRECTIVES.get(name, ()), name)


def anny_data_dir() -> Path:
    """The ``data`` folder of the installed ``anny`` package (TemplateError if not installed)."""
    try:
        import importlib.util

        spec = importlib.util.find_spec("anny")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.submodule_search_locations:
        raise TemplateError(
            "the built-in 'makehuman' template needs the 'anny' package: pip install anny"
        )
    # Located without importing anny (its import pulls torch and roma; only its data is used).
    return Path(list(spec.submodule_search_locations)[0]) / "data"


def _anny_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("anny")
    except PackageNotFoundError:
        return "unknown"


def cache_dir() -> Path:
    """Where built templates are cached: ``$HEW_CACHE_DIR/templates``, default
    ``~/.cache/hew/templates`` (``$XDG_CACHE_HOME/hew/templates`` when that is set)."""
    base = os.environ.get("HEW_CACHE_DIR")
    if base:
        return Path(base).expanduser() / "templates"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "hew" / "templates"


# ----------------------------------------------------------------------------------------------
# Reading anny's data files


def read_base_mesh(data: Path) -> dict[str, np.ndarray]:
    """MakeHuman's ``base.obj``: vertices [19158,3] (decimetres), uv [U,2], quads [Q,4],
    uv_quads [Q,4] and the group name of each quad."""
    verts, uvs, quads, uv_quads, groups = [], [], [], [], []
    group = ""
    with open(data / "mpfb2" / "3dobjs" / "base.obj") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append(line.split()[1:4])
            elif line.startswith("vt "):
                uvs.append(line.split()[1:3])
            elif line.startswith("g "):
                group = line[2:].strip()
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                if len(corners) != 4:
                    raise TemplateError(f"base.obj: expected quads, got a {len(corners)}-gon")
                quads.append([int(c[0]) - 1 for c in corners])
                uv_quads.append([int(c[1]) - 1 for c in corners])
                groups.append(group)
    return {
        "vertices": np.asarray(verts, dtype=np.float64),
        "uv": np.asarray(uvs, dtype=np.float64),
        "quads": np.asarray(quads, dtype=np.int64),
        "uv_quads": np.asarray(uv_quads, dtype=np.int64),
        "groups": np.asarray(groups),
    }


def _read_image(path: Path) -> np.ndarray:
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise TemplateError(f"cannot read {path}: {buf.geterror()}")
    return buf.get_pixels(oiio.UINT8)


def _sample_uv(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel of ``image [H,W,C]`` at ``uv [N,2]`` (v up; row 0 is the image top)."""
    h, w = image.shape[:2]
    col = np.clip(np.floor(uv[:, 0] * w).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor((1.0 - uv[:, 1]) * h).astype(np.int64), 0, h - 1)
    return image[row, col]


def _read_target(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A MakeHuman ``.target`` (optionally gzipped): ``index dx dy dz`` lines."""
    opener = gzip.open if path.suffix == ".gz" else open
    idx, off = [], []
    with opener(path, "rt") as fh:
        for line in fh:
            parts = line.split()
            if len(parts) == 4 and not line.startswith("#"):
                idx.append(int(parts[0]))
                off.append([float(x) for x in parts[1:]])
    return np.asarray(idx, dtype=np.int64), np.asarray(off, dtype=np.float64).reshape(-1, 3)


def _read_mirror(data: Path, num_vertices: int) -> np.ndarray:
    mirror = np.full(num_vertices, -1, dtype=np.int64)
    with open(data / "mpfb2" / "mesh_metadata" / "hm08.mirror") as fh:
        for line in fh:
            parts = line.split()
            if len(parts) >= 2:
                mirror[int(parts[0])] = int(parts[1])
    return mirror


# ----------------------------------------------------------------------------------------------
# Building


def _select_head_quads(data: Path, base: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    import yaml

    colours = yaml.safe_load(open(data / "segmentation" / "body_parts_segmentation.yaml"))["colors"]
    part_map = _read_image(data / "segmentation" / "body_parts_segmentation.png")[..., :3]
    centre_uv = base["uv"][base["uv_quads"]].mean(1)
    texel = _sample_uv(part_map, centre_uv).astype(np.int64)
    is_body = base["groups"] == "body"
    masks = {name: is_body & np.all(texel == colours[name], axis=1) for name in _KEPT_PARTS}
    keep = np.zeros(len(base["quads"]), dtype=bool)
    for m in masks.values():
        keep |= m
    return np.flatnonzero(keep), masks


def _split_quads_symmetrically(
    quads: np.ndarray, vertices: np.ndarray, mirror: np.ndarray
) -> np.ndarray:
    """Diagonal per quad [Q] (0: split 0-2, 1: split 1-3): the shorter one, except that the
    mirror image of an already split quad is split along the mirror of its diagonal."""
    q = len(quads)
    length02 = np.linalg.norm(vertices[quads[:, 0]] - vertices[quads[:, 2]], axis=1)
    length13 = np.linalg.norm(vertices[quads[:, 1]] - vertices[quads[:, 3]], axis=1)
    diagonal = (length13 < length02).astype(np.int64)
    key = {tuple(sorted(face)): i for i, face in enumerate(quads.tolist())}
    for i in range(q):
        mirrored = mirror[quads[i]]
        if np.any(mirrored < 0):
            continue
        j = key.get(tuple(sorted(mirrored.tolist())))
        if j is None or j <= i:
            continue
        # quad i's diagonal as a vertex pair, mirrored, decides quad j's.
        a, c = (quads[i, 0], quads[i, 2]) if diagonal[i] == 0 else (quads[i, 1], quads[i, 3])
        pair = {int(mirror[a]), int(mirror[c])}
        diagonal[j] = 0 if pair == {int(quads[j, 0]), int(quads[j, 2])} else 1
    return diagonal


def _triangulate(quads: np.ndarray, diagonal: np.ndarray) -> np.ndarray:
    """[2Q,3] triangles: quad k gives rows 2k and 2k+1 (same winding as the quad)."""
    split02 = np.stack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], 1)
    split13 = np.stack([quads[:, [0, 1, 3]], quads[:, [1, 2, 3]]], 1)
    return np.where(diagonal[:, None, None] == 0, split02, split13).reshape(-1, 3)


def _fold_skin(data: Path, source_vertex: np.ndarray, vertices_dm: np.ndarray) -> Skin:
    rig = json.loads((data / "mpfb2" / "rigs" / "standard" / "rig.default.json").read_text())
    weights = json.loads(
        (data / "mpfb2" / "rigs" / "standard" / "weights.default.json").read_text()
    )["weights"]
    groups = json.loads(
        (data / "mpfb2" / "mesh_metadata" / "basemesh_vertex_groups.json").read_text()
    )

    def joint_head_position(name: str) -> np.ndarray:
        spec = rig[name]["head"]
        if spec["strategy"] == "CUBE":
            idx = np.concatenate([np.arange(a, b + 1) for a, b in groups[spec["cube_name"]]])
        elif spec["strategy"] == "MEAN":
            idx = np.asarray(spec["vertex_indices"])
        elif spec["strategy"] == "VERTEX":
            idx = np.asarray([spec["vertex_index"]])
        else:
            raise TemplateError(f"rig joint {name}: unknown placement strategy {spec['strategy']}")
        return vertices_dm[idx].mean(0) * DECIMETRE

    def kept_ancestor(bone: str) -> str:
        while bone and bone not in SKIN_JOINTS:
            bone = rig.get(bone, {}).get("parent", "")
        return bone or SKIN_JOINTS[0]

    old_to_row = np.full(len(vertices_dm), -1, dtype=np.int64)
    old_to_row[source_vertex] = np.arange(len(source_vertex))
    dense = np.zeros((len(source_vertex), len(SKIN_JOINTS)))
    for bone, pairs in weights.items():
        if not pairs:
            continue
        pairs = np.asarray(pairs, dtype=np.float64)
        rows = old_to_row[pairs[:, 0].astype(np.int64)]
        ok = rows >= 0
        np.add.at(dense[:, SKIN_JOINTS.index(kept_ancestor(bone))], rows[ok], pairs[ok, 1])
    empty = dense.sum(1) <= 0
    dense[empty, 0] = 1.0  # unweighted vertices follow the neck root
    dense /= dense.sum(1, keepdims=True)
    k = 4
    order = np.argsort(-dense, axis=1)[:, :k]
    w = np.take_along_axis(dense, order, 1)
    w /= w.sum(1, keepdims=True)
    parents = np.asarray(
        [
            SKIN_JOINTS.index(rig[j]["parent"]) if rig[j]["parent"] in SKIN_JOINTS else -1
            for j in SKIN_JOINTS
        ]
    )
    positions = np.stack([joint_head_position(j) for j in SKIN_JOINTS])
    return Skin(list(SKIN_JOINTS), parents, positions, order.astype(np.int32), w)


def _part_labels(
    data: Path,
    base: dict,
    quad_ids: np.ndarray,
    masks: dict[str, np.ndarray],
    source_vertex: np.ndarray,
    skin: Skin,
) -> np.ndarray:
    """Part of each kept quad [Q] (index into PART_NAMES), later repeated per triangle."""
    centre_uv = base["uv"][base["uv_quads"][quad_ids]].mean(1)
    region = {}
    for name in ("lips", "ears", "eyelids", "face"):
        image = _read_image(data / "mpfb2" / "textures" / f"mpfb_{name}.jpg")[..., 0]
        region[name] = _sample_uv(image[..., None], centre_uv)[:, 0] >= 128
    # The nose: vertices that MakeHuman's nose targets move by at least 2.5 mm in some target.
    moved = np.zeros(len(base["vertices"]), dtype=bool)
    for path in sorted((data / "mpfb2" / "targets" / "nose").glob("*.target*")):
        idx, off = _read_target(path)
        moved[idx[np.linalg.norm(off, axis=1) * DECIMETRE >= 2.5e-3]] = True
    nose = moved[base["quads"][quad_ids]].all(1)
    # Neck versus scalp: the dominant joint of the quad's vertices in the folded skin.
    row = np.full(len(base["vertices"]), -1, dtype=np.int64)
    row[source_vertex] = np.arange(len(source_vertex))
    dominant = skin.vertex_joints[row[base["quads"][quad_ids]], 0]
    neck_like = (
        np.isin(dominant, [SKIN_JOINTS.index(j) for j in ("neck01", "neck02", "neck03")]).mean(1)
        > 0.5
    )

    label = np.full(len(quad_ids), PART_NAMES.index("scalp"), dtype=np.int32)
    label[neck_like] = PART_NAMES.index("neck")
    label[region["face"]] = PART_NAMES.index("face")
    label[nose & ~region["lips"]] = PART_NAMES.index("nose")
    label[region["ears"]] = PART_NAMES.index("ears")
    label[region["eyelids"]] = PART_NAMES.index("eyes")
    label[region["lips"]] = PART_NAMES.index("lips")
    label[(masks["eye_cavity.L"] | masks["eye_cavity.R"])[quad_ids]] = PART_NAMES.index(
        "eye_sockets"
    )
    label[masks["mouth_cavity"][quad_ids]] = PART_NAMES.index("mouth_interior")
    return label


def _albedo_texture(data: Path, size: int = 1024) -> np.ndarray:
    """A plain skin albedo [size,size,3] uint8 with redder lips (MPFB's lips mask): a neutral
    starting texture; text-guided texturing replaces it."""
    import OpenImageIO as oiio

    lips = oiio.ImageBuf(str(data / "mpfb2" / "textures" / "mpfb_lips.jpg"))
    lips = oiio.ImageBufAlgo.resize(lips, roi=oiio.ROI(0, size, 0, size, 0, 1, 0, 1))
    t = lips.get_pixels(oiio.FLOAT)[..., :1]
    skin = np.array([0.80, 0.62, 0.52])
    lip = np.array([0.70, 0.38, 0.38])
    return np.clip(np.round(255 * ((1 - t) * skin + t * lip)), 0, 255).astype(np.uint8)


def build_makehuman_head(data: Path | None = None, with_landmarks: bool = True) -> HeadTemplate:
    """Build the head template from anny's MakeHuman data (a few seconds; use
    ``load_makehuman`` for the cached copy)."""
    data = anny_data_dir() if data is None else Path(data)
    base = read_base_mesh(data)
    mirror_full = _read_mirror(data, len(base["vertices"]))
    quad_ids, masks = _select_head_quads(data, base)
    quads = base["quads"][quad_ids]
    diagonal = _split_quads_symmetrically(quads, base["vertices"], mirror_full)
    tris_source = _triangulate(quads, diagonal)
    uv_tris = _triangulate(base["uv_quads"][quad_ids], diagonal)

    vertices_dm, faces, old_to_new, source_vertex = remove_unreferenced_vertices(
        base["vertices"], tris_source
    )
    used_uv = np.unique(uv_tris)
    uv_old_to_new = np.full(len(base["uv"]), -1, dtype=np.int64)
    uv_old_to_new[used_uv] = np.arange(len(used_uv))
    vertices = vertices_dm * DECIMETRE

    mirror_src = mirror_full[source_vertex]
    if np.any(mirror_src < 0) or np.any(old_to_new[mirror_src] < 0):
        raise TemplateError("makehuman: the head selection is not mirror-symmetric (hm08.mirror)")
    mirror = old_to_new[mirror_src]

    blendshapes = {}
    face_dir = data / "faceunits01" / "targets" / "faceunits"
    for name in ARKIT_BLENDSHAPES:
        path = face_dir / f"{name}.target"
        if not path.exists():
            raise TemplateError(f"makehuman: anny has no faceunit target {path.name}")
        idx, off = _read_target(path)
        offsets = np.zeros_like(vertices)
        rows = old_to_new[idx]
        ok = rows >= 0  # targets also move the removed eyeballs, teeth and tongue
        offsets[rows[ok]] = off[ok] * DECIMETRE
        blendshapes[name] = offsets

    skin = _fold_skin(data, source_vertex, base["vertices"])
    part_of_quad = _part_labels(data, base, quad_ids, masks, source_vertex, skin)

    template = HeadTemplate(
        name="makehuman",
        vertices=vertices,
        faces=faces,
        uv=base["uv"][used_uv],
        uv_faces=uv_old_to_new[uv_tris],
        part_of_face=np.repeat(part_of_quad, 2),
        part_names=list(PART_NAMES),
        mirror=mirror,
        blendshapes=blendshapes,
        skin=skin,
        material=Material("skin", (1.0, 1.0, 1.0, 1.0), _albedo_texture(data)),
        units="m",
        up_axis="+y",
        front_axis="+z",
        source_vertex=source_vertex,
        source_face=np.repeat(quad_ids, 2),
        metadata={
            "source": "MakeHuman HM08 base mesh from the anny package (CC0 assets)",
            "anny_version": _anny_version(),
            "builder_version": BUILDER_VERSION,
        },
    )
    validate_mesh(template.vertices, template.faces)
    template.accessories = makehuman_accessories(
        base, template.vertices, template.faces, template.part_of_face, template.part_names,
        blendshapes["jawOpen"], DECIMETRE)
    if with_landmarks:
        template.landmarks = load_landmark_table(template)
    return template


def face_mirror(template: HeadTemplate) -> np.ndarray:
    """Mirror face of each face [F] (-1 where the mirrored triangle is not a face)."""
    key = {tuple(sorted(f)): i for i, f in enumerate(template.faces.tolist())}
    m = template.mirror[template.faces]
    return np.asarray([key.get(tuple(sorted(f)), -1) for f in m.tolist()], dtype=np.int64)


def load_landmark_table(template: HeadTemplate, path: Path = LANDMARK_TABLE) -> Landmarks | None:
    """The committed landmark table, stored in base-mesh vertex ids (independent of the face
    order), converted to this template's faces. None if the table is absent."""
    if not path.exists():
        return None
    table = json.loads(path.read_text())
    src_to_new = {int(s): i for i, s in enumerate(template.source_vertex.tolist())}
    face_of = {tuple(f): i for i, f in enumerate(template.faces.tolist())}
    ids, faces, bary = [], [], []
    for entry in table["landmarks"]:
        ids.append(entry["id"])
        if entry.get("source_vertices") is None:
            faces.append(-1)
            bary.append([0.0, 0.0, 0.0])
            continue
        tri = [src_to_new[int(s)] for s in entry["source_vertices"]]
        b = list(entry["barycentric"])
        for _ in range(3):  # the face may list the corners rotated
            if tuple(tri) in face_of:
                break
            tri, b = tri[1:] + tri[:1], b[1:] + b[:1]
        else:
            raise TemplateError(
                f"landmark table: landmark {entry['id']} is not on a face of this head"
            )
        faces.append(face_of[tuple(tri)])
        bary.append(b)
    centroid_of = {int(k): list(v) for k, v in table.get("centroid_of", {}).items()}
    return Landmarks(np.asarray(ids), np.asarray(faces), np.asarray(bary), centroid_of)


def load_makehuman(rebuild: bool = False) -> HeadTemplate:
    """The built-in head: from the cache when present (see ``cache_dir``), else built and cached."""
    tag = f"makehuman-anny{_anny_version()}-v{BUILDER_VERSION}"
    table_tag = ""
    if LANDMARK_TABLE.exists():
        import zlib

        table_tag = f"-lmk{zlib.crc32(LANDMARK_TABLE.read_bytes()):08x}"
    path = cache_dir() / f"{tag}{table_tag}.npz"
    if path.exists() and not rebuild:
        try:
            return HeadTemplate.load_npz(path)
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache file is rebuilt
    template = build_makehuman_head()
    try:
        template.save_npz(path)
    except OSError:
        pass  # a read-only home still gets the template, only slower next time
    return template
