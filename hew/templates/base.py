"""The head template: a triangle mesh with the attributes artists need (UVs, landmarks, parts,
symmetry, blendshapes, skin, material), kept through deformation and export.

Conventions for every built-in template: metres, +y up, the face looks along +z, triangles
wound counter-clockwise seen from outside. A template loaded from an arbitrary file keeps the
file's units and axes (``units``/``up_axis`` say what is known).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hew.errors import HewError
from hew.mesh.validate import MeshError, MeshReport, validate_mesh

__all__ = [
    "HeadTemplate",
    "Landmarks",
    "Material",
    "Skin",
    "TemplateError",
    "mirror_plane",
]


class TemplateError(HewError, ValueError):
    """A template file or attribute that hew cannot use."""


@dataclass
class Landmarks:
    """MediaPipe Face Mesh landmarks as surface points of a template.

    ``ids [L]`` MediaPipe landmark ids; ``faces [L]`` the template face each lies on and
    ``barycentric [L,3]`` its weights over that face's corners. A landmark with ``faces == -1``
    is the centroid of other landmarks, ``centroid_of[id]`` (the pupils 468/473: the eyes are
    holes, so they are the centroid of the eye contour, as the ControlNet annotator's note says).
    """

    ids: np.ndarray  # [L] int32
    faces: np.ndarray  # [L] int32, -1 for centroid landmarks
    barycentric: np.ndarray  # [L,3] float64
    centroid_of: dict[int, list[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, dtype=np.int32)
        self.faces = np.asarray(self.faces, dtype=np.int32)
        self.barycentric = np.asarray(self.barycentric, dtype=np.float64).reshape(-1, 3)
        if not (len(self.ids) == len(self.faces) == len(self.barycentric)):
            raise TemplateError("landmark ids, faces and barycentric must have the same length")
        missing = [
            i
            for i, f in zip(self.ids.tolist(), self.faces.tolist(), strict=True)
            if f < 0 and i not in self.centroid_of
        ]
        if missing:
            raise TemplateError(f"landmarks {missing} have no face and no centroid definition")

    def __len__(self) -> int:
        return len(self.ids)

    def index(self, mediapipe_id: int) -> int:
        """Row of a MediaPipe id in these arrays (KeyError if absent)."""
        rows = np.flatnonzero(self.ids == mediapipe_id)
        if len(rows) == 0:
            raise KeyError(f"landmark {mediapipe_id} is not on this template")
        return int(rows[0])

    def vertex_weights(self, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Landmarks as sparse vertex combinations: ``(vertex_ids [L,K] int64, weights [L,K])``
        with ``position_l = sum_k weights[l,k] * V[vertex_ids[l,k]]`` (padded with weight 0),
        so a loss can gather them on any device."""
        faces = np.asarray(faces)
        rows: list[dict[int, float]] = []
        surface: dict[int, dict[int, float]] = {}
        ids, fids = self.ids.tolist(), self.faces.tolist()
        for lid, f, b in zip(ids, fids, self.barycentric, strict=True):
            if f >= 0:
                combo: dict[int, float] = {}
                for v, w in zip(faces[f].tolist(), b.tolist(), strict=True):
                    combo[v] = combo.get(v, 0.0) + w
                surface[lid] = combo
        for lid, f in zip(self.ids.tolist(), self.faces.tolist(), strict=True):
            if f >= 0:
                rows.append(surface[lid])
            else:
                members = self.centroid_of[lid]
                combo = {}
                for m in members:
                    for v, w in surface[m].items():
                        combo[v] = combo.get(v, 0.0) + w / len(members)
                rows.append(combo)
        k = max(len(r) for r in rows) if rows else 3
        idx = np.zeros((len(rows), k), dtype=np.int64)
        wts = np.zeros((len(rows), k), dtype=np.float64)
        for i, r in enumerate(rows):
            idx[i, : len(r)] = list(r.keys())
            wts[i, : len(r)] = list(r.values())
        return idx, wts

    def positions(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Landmark positions [L,3] on a mesh with the template's topology."""
        idx, w = self.vertex_weights(faces)
        return (np.asarray(vertices)[idx] * w[..., None]).sum(1)

    def to_json(self) -> dict:
        return {
            "ids": self.ids.tolist(),
            "faces": self.faces.tolist(),
            "barycentric": self.barycentric.tolist(),
            "centroid_of": {str(k): v for k, v in self.centroid_of.items()},
        }

    @classmethod
    def from_json(cls, data: dict) -> Landmarks:
        return cls(
            np.asarray(data["ids"]),
            np.asarray(data["faces"]),
            np.asarray(data["barycentric"]),
            {int(k): list(v) for k, v in data.get("centroid_of", {}).items()},
        )


@dataclass
class Skin:
    """Linear-blend skinning: ``joint_names [J]``, ``parents [J]`` (-1 for a root),
    ``joint_positions [J,3]`` (rest pose, world), ``vertex_joints [V,K]`` and
    ``vertex_weights [V,K]`` (rows sum to 1)."""

    joint_names: list[str]
    parents: np.ndarray  # [J] int32
    joint_positions: np.ndarray  # [J,3] float64
    vertex_joints: np.ndarray  # [V,K] int32
    vertex_weights: np.ndarray  # [V,K] float64

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int32)
        self.joint_positions = np.asarray(self.joint_positions, dtype=np.float64)
        self.vertex_joints = np.asarray(self.vertex_joints, dtype=np.int32)
        self.vertex_weights = np.asarray(self.vertex_weights, dtype=np.float64)
        j = len(self.joint_names)
        if self.parents.shape != (j,) or self.joint_positions.shape != (j, 3):
            raise TemplateError(
                "skin: parents [J] and joint_positions [J,3] must match joint_names"
            )
        if self.vertex_joints.shape != self.vertex_weights.shape:
            raise TemplateError("skin: vertex_joints and vertex_weights must have the same shape")
        if np.any(self.parents >= np.arange(j)):
            raise TemplateError("skin: each joint's parent must come before it (-1 for roots)")
        if len(self.vertex_joints) and (
            self.vertex_joints.min() < 0 or self.vertex_joints.max() >= j
        ):
            raise TemplateError("skin: vertex_joints index outside the joint list")


@dataclass
class Material:
    """Base colour (RGBA in [0,1]) and an optional albedo texture ``[H,W,3|4]`` uint8 or float
    (row 0 is the top of the image, glTF/PNG order: v = 1 - row / H)."""

    name: str = "skin"
    base_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    texture: np.ndarray | None = None
    roughness: float = 0.8
    metallic: float = 0.0


def mirror_plane(vertices: np.ndarray, mirror: np.ndarray | None, axis: int = 0) -> float:
    """The coordinate ``c`` of the mirror plane ``x_axis = c`` of ``vertices`` [V, 3] under the
    vertex mirror map ``mirror`` [V] (-1 where unknown): the mean midpoint of the known pairs.
    The -1 entries are left out (indexing with them would read the last vertex). The one place
    fit, generate and the iteration take their symmetry plane from."""
    if mirror is None:
        raise TemplateError("the template has no mirror map: a symmetry plane needs one (drop "
                            "symmetry/symmetrize, or give the template a mirror map)")
    v = np.asarray(vertices, dtype=np.float64)
    m = np.asarray(mirror, dtype=np.int64)
    if m.shape != (len(v),):
        raise TemplateError(f"mirror must be [V]={len(v)}, got {m.shape}")
    known = m >= 0
    if not np.any(known):
        raise TemplateError("the mirror map has no known pairs (every entry is -1): a symmetry "
                            "plane needs at least one; drop symmetry/symmetrize")
    return float(np.mean(0.5 * (v[known, axis] + v[m[known], axis])))


@dataclass
class HeadTemplate:
    """A template head mesh and its attributes.

    vertices [V,3] float64; faces [F,3] int32; uv [U,2] float64 with uv_faces [F,3] int32
    (per-corner UVs: corner c of face f has uv[uv_faces[f,c]]); landmarks; part_of_face [F]
    int32 indexing part_names; mirror [V] int32 (the mirror vertex, itself on the midline, -1
    where unknown); blendshapes {name: [V,3] offsets}; skin; material.
    ``source_vertex [V]`` and ``source_face [F]`` map back to the file the template came from.
    ``accessories``: eyes, teeth, tongue as separate rigid meshes
    (``hew.templates.accessories.Accessory``), outside the deformed head mesh.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    landmarks: Landmarks | None = None
    part_of_face: np.ndarray | None = None
    part_names: list[str] = field(default_factory=list)
    mirror: np.ndarray | None = None
    blendshapes: dict[str, np.ndarray] = field(default_factory=dict)
    skin: Skin | None = None
    material: Material = field(default_factory=Material)
    units: str = "m"
    up_axis: str = "+y"
    front_axis: str = "+z"
    source_vertex: np.ndarray | None = None
    source_face: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    accessories: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int32)
        nv, nf = len(self.vertices), len(self.faces)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise TemplateError(f"vertices must be [V,3], got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise TemplateError(f"faces must be [F,3], got {self.faces.shape}")
        if (self.uv is None) != (self.uv_faces is None):
            raise TemplateError("uv and uv_faces come together (per-corner UVs)")
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64)
            self.uv_faces = np.asarray(self.uv_faces, dtype=np.int32)
            if self.uv.ndim != 2 or self.uv.shape[1] != 2 or self.uv_faces.shape != (nf, 3):
                raise TemplateError(
                    f"uv must be [U,2] and uv_faces [F,3]=({nf}, 3), got {self.uv.shape}, "
                    f"{self.uv_faces.shape}"
                )
            if self.uv_faces.size and (
                self.uv_faces.min() < 0 or self.uv_faces.max() >= len(self.uv)
            ):
                raise TemplateError("uv_faces index outside uv")
        if self.part_of_face is not None:
            self.part_of_face = np.asarray(self.part_of_face, dtype=np.int32)
            if self.part_of_face.shape != (nf,):
                raise TemplateError(f"part_of_face must be [F]={nf}, got {self.part_of_face.shape}")
            if nf and (
                self.part_of_face.min() < 0 or self.part_of_face.max() >= len(self.part_names)
            ):
                raise TemplateError("part_of_face indexes outside part_names")
        if self.mirror is not None:
            self.mirror = np.asarray(self.mirror, dtype=np.int32)
            if self.mirror.shape != (nv,):
                raise TemplateError(f"mirror must be [V]={nv}, got {self.mirror.shape}")
            known = self.mirror >= 0
            if np.any(self.mirror >= nv) or np.any(
                self.mirror[self.mirror[known]] != np.flatnonzero(known)
            ):
                raise TemplateError("mirror must be an involution (mirror[mirror[v]] == v)")
        for key, offsets in list(self.blendshapes.items()):
            offsets = np.asarray(offsets, dtype=np.float64)
            if offsets.shape != (nv, 3):
                raise TemplateError(
                    f"blendshape {key!r} must be [V,3]={nv, 3}, got {offsets.shape}"
                )
            self.blendshapes[key] = offsets
        if self.skin is not None and len(self.skin.vertex_joints) != nv:
            raise TemplateError("skin must give joints and weights for every vertex")
        if self.landmarks is not None and len(self.landmarks):
            bad = self.landmarks.faces >= nf
            if bad.any():
                raise TemplateError(
                    f"landmarks on faces outside 0..{nf - 1}: {self.landmarks.ids[bad][:10]}"
                )

    # ------------------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def validate(self, **kwargs) -> MeshReport:
        """``hew.mesh.validate.validate_mesh`` on the template (raises MeshError)."""
        return validate_mesh(self.vertices, self.faces, **kwargs)

    def part_mask(self, names: str | list[str]) -> np.ndarray:
        """Faces [F] bool in the named parts (TemplateError naming the known parts otherwise)."""
        names = [names] if isinstance(names, str) else list(names)
        if self.part_of_face is None:
            raise TemplateError(f"template {self.name!r} has no part labels")
        unknown = [n for n in names if n not in self.part_names]
        if unknown:
            raise TemplateError(f"unknown parts {unknown}; this template has {self.part_names}")
        ids = [self.part_names.index(n) for n in names]
        return np.isin(self.part_of_face, ids)

    def landmark_positions(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """Landmark positions [L,3] on ``vertices`` (default the template's own)."""
        if self.landmarks is None:
            raise TemplateError(f"template {self.name!r} has no landmarks")
        v = self.vertices if vertices is None else vertices
        return self.landmarks.positions(v, self.faces)

    def with_vertices(
        self, vertices: np.ndarray, name: str | None = None, blendshapes=None
    ) -> HeadTemplate:
        """A copy with new vertex positions (a deformed avatar): same topology and attributes.
        Blendshapes are kept as given unless ``blendshapes`` replaces them (see
        ``hew.templates.transfer_blendshapes`` for offsets that follow the new shape). The
        accessories follow the new surface (``hew.templates.accessories.place_accessories``)."""
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.shape != self.vertices.shape:
            raise TemplateError(f"vertices must be {self.vertices.shape}, got {vertices.shape}")
        shapes = dict(self.blendshapes if blendshapes is None else blendshapes)
        accessories = []
        if self.accessories:
            from hew.templates.accessories import place_accessories

            accessories = place_accessories(self, vertices, shapes)
        return dataclasses.replace(
            self,
            vertices=vertices,
            name=name or self.name,
            blendshapes=shapes,
            accessories=accessories,
        )

    # ------------------------------------------------------------------------------------
    # A self-contained .npz (the cache format of built-in templates).
    def save_npz(self, path: str | Path) -> None:
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"vertices": self.vertices, "faces": self.faces}
        meta = {
            "name": self.name,
            "part_names": self.part_names,
            "units": self.units,
            "up_axis": self.up_axis,
            "front_axis": self.front_axis,
            "metadata": self.metadata,
            "blendshape_names": list(self.blendshapes),
            "material": {
                "name": self.material.name,
                "base_color": list(self.material.base_color),
                "roughness": self.material.roughness,
                "metallic": self.material.metallic,
            },
        }
        for key in ("uv", "uv_faces", "part_of_face", "mirror", "source_vertex", "source_face"):
            value = getattr(self, key)
            if value is not None:
                arrays[key] = value
        if self.blendshapes:
            arrays["blendshapes"] = np.stack([self.blendshapes[k] for k in self.blendshapes])
        if self.material.texture is not None:
            arrays["texture"] = self.material.texture
        if self.landmarks is not None:
            meta["landmarks"] = self.landmarks.to_json()
        if self.skin is not None:
            meta["joint_names"] = self.skin.joint_names
            arrays["skin_parents"] = self.skin.parents
            arrays["skin_joint_positions"] = self.skin.joint_positions
            arrays["skin_vertex_joints"] = self.skin.vertex_joints
            arrays["skin_vertex_weights"] = self.skin.vertex_weights
        if self.accessories:
            meta["accessories"] = [a.to_json() for a in self.accessories]
            for i, acc in enumerate(self.accessories):
                arrays.update({f"accessory{i}_{k}": x for k, x in acc.arrays().items()})
        arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)  # atomic: a concurrent reader never sees half a file

    @classmethod
    def load_npz(cls, path: str | Path) -> HeadTemplate:
        """A template written by ``save_npz``; TemplateError naming what a file lacks."""
        import zipfile

        from hew.mesh.io import input_file

        path = input_file(path, "template .npz")
        hint = "not a hew template (write one with `hew template NAME --out FILE.npz`)"
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise TemplateError(f"{path}: not a readable .npz ({exc}); {hint}") from exc
        missing = sorted({"vertices", "faces", "meta_json"} - set(a))
        if missing:
            raise TemplateError(f"{path}: {hint}: it lacks the arrays {missing}")
        try:
            return cls._from_npz_arrays(a)
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, TemplateError):
                raise TemplateError(f"{path}: {exc}") from exc
            what = f"the entry {exc}" if isinstance(exc, KeyError) else f"a bad entry ({exc})"
            raise TemplateError(f"{path}: {hint}: {what}") from exc

    @classmethod
    def _from_npz_arrays(cls, a: dict[str, np.ndarray]) -> HeadTemplate:
        meta = json.loads(a.pop("meta_json").tobytes().decode())
        names = meta["blendshape_names"]
        shapes = a.pop("blendshapes", np.zeros((0,) + a["vertices"].shape))
        skin = None
        if "joint_names" in meta:
            skin = Skin(
                meta["joint_names"],
                a.pop("skin_parents"),
                a.pop("skin_joint_positions"),
                a.pop("skin_vertex_joints"),
                a.pop("skin_vertex_weights"),
            )
        m = meta["material"]
        material = Material(
            m["name"], tuple(m["base_color"]), a.pop("texture", None), m["roughness"], m["metallic"]
        )
        landmarks = Landmarks.from_json(meta["landmarks"]) if "landmarks" in meta else None
        accessories = []
        if meta.get("accessories"):
            from hew.templates.accessories import Accessory

            for i, entry in enumerate(meta["accessories"]):
                prefix = f"accessory{i}_"
                parts = {k[len(prefix):]: a.pop(k) for k in list(a) if k.startswith(prefix)}
                accessories.append(Accessory.from_parts(entry, parts))
        return cls(
            name=meta["name"],
            vertices=a["vertices"],
            faces=a["faces"],
            uv=a.get("uv"),
            uv_faces=a.get("uv_faces"),
            landmarks=landmarks,
            part_of_face=a.get("part_of_face"),
            part_names=list(meta["part_names"]),
            mirror=a.get("mirror"),
            blendshapes={n: shapes[i].astype(np.float64) for i, n in enumerate(names)},
            skin=skin,
            material=material,
            units=meta["units"],
            up_axis=meta["up_axis"],
            front_axis=meta["front_axis"],
            source_vertex=a.get("source_vertex"),
            source_face=a.get("source_face"),
            metadata=meta["metadata"],
            accessories=accessories,
        )


def _check_mesh(vertices: np.ndarray, faces: np.ndarray, what: str) -> MeshReport:
    try:
        return validate_mesh(vertices, faces)
    except MeshError as exc:
        raise MeshError(f"{what}: {exc}", exc.problems) from exc
