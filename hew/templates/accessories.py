"""Eyes, teeth and tongue: separate meshes kept beside a template's head mesh ("accessories").

They take no part in the deformation (no Jacobians, no Poisson solve, no SDS renders), as in the
HeadEvolver paper, which removes the eyeballs before optimising. Instead each one follows the
avatar rigidly: a similarity fitted (``hew.fit.robust_umeyama``) from the template's positions
of its ``anchors`` (the head vertices around it: the eye socket and eyelids for an eye, the lips
and mouth cavity for the teeth and tongue) to the avatar's positions of the same vertices.

Posing (``pose_accessories``):
- eyes turn about their centre by yaw (about the eye's up axis, positive towards +x, the
  subject's left) and pitch (about its right axis, positive down), the same convention as the
  head angles of ``hew.animate``. ARKit's eyeLook weights map to angles by ``EYE_LOOK_DEGREES``:
  the angles MakeHuman's own faceunit targets turn its eye helper by at weight 1 (measured with
  ``umeyama`` on the helper's 72 vertices: in/out 15.0 and 15.3 degrees, up 9.8, down 11.4),
  so the iris turns as far as the eyelid shapes expect. Curves with eye angles (Live Link Face's
  ``LeftEyeYaw`` ...) give the angles directly and then the eyeLook weights only move the lids.
- the lower teeth and the tongue turn with ``jawOpen`` about the jaw hinge, which is estimated
  from the head's own ``jawOpen`` displacement field (``jaw_hinge``): the rigid motion fitted to
  the vertices it moves most (the chin), as an axis, an angle per unit weight and a point.

The MakeHuman helpers: ``helper-l-eye`` / ``helper-r-eye`` are 72-vertex proxy spheres, too
coarse to show an iris, so each eye is a UV sphere at its helper's centre (least-squares sphere
fit), with rings at the pupil and iris edges so that per-vertex colours draw them sharply. The
helper's radius (14.95 mm) bulges up to 2.8 mm through the lid margins of the head, so the
eyeball's radius is the distance to the nearest lid-margin vertex less 0.2 mm: 11.93 mm. The
teeth (68 vertices each) and tongue (226) helpers are used as they are: proxy shapes, but they
read as teeth and tongue.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from hew.templates.base import TemplateError

__all__ = [
    "ACCESSORY_COLOURS",
    "EYE_LOOK_DEGREES",
    "Accessory",
    "eye_angles_from_weights",
    "eyeball_accessories",
    "jaw_hinge",
    "place_accessories",
    "pose_accessories",
    "uv_sphere_eye",
]

# Per-weight eye angles (degrees) of ARKit's eyeLook shapes, from MakeHuman's faceunit targets
# (see the module docstring).
EYE_LOOK_DEGREES = {"in": 15.0, "out": 15.0, "up": 9.8, "down": 11.4}
ACCESSORY_COLOURS = {
    "sclera": (0.93, 0.92, 0.89),
    "iris": (0.28, 0.42, 0.55),
    "pupil": (0.03, 0.03, 0.03),
    "teeth": (0.92, 0.89, 0.80),
    "tongue": (0.80, 0.42, 0.45),
}
# Iris and pupil radii as fractions of the eye radius: a human eye's 6 mm and 2 mm of 12 mm.
IRIS_RADIUS_FRACTION = 0.5
PUPIL_RADIUS_FRACTION = 0.17
DRIVERS = ("eye_left", "eye_right", "jaw", "")
RIM_CLEARANCE = 2e-4  # metres between the eyeball and the nearest lid-margin vertex


@dataclass
class Accessory:
    """One rigid accessory mesh of a template: ``vertices [N,3]``, ``faces [M,3]`` (CCW from
    outside), ``colors [N,3]`` in [0,1] (per vertex; each face is one colour), ``pivot [3]`` (an
    eye's centre, the jaw hinge point for the jaw's parts, the centre otherwise), ``frame [3,3]``
    (columns: the accessory's right, up and forward axes; an eye looks along its forward axis,
    the jaw turns about its right axis), ``angle_per_weight`` (radians of jaw turn per unit of
    ``jawOpen``), ``driver`` (``eye_left``, ``eye_right``, ``jaw`` or ``""``) and ``anchors [K]``
    (the head vertices whose motion places it)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    pivot: np.ndarray
    frame: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    angle_per_weight: float = 0.0
    driver: str = ""
    anchors: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    roughness: float = 0.5

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, np.int32).reshape(-1, 3)
        self.colors = np.asarray(self.colors, np.float64).reshape(-1, 3)
        self.pivot = np.asarray(self.pivot, np.float64).reshape(3)
        self.frame = np.asarray(self.frame, np.float64).reshape(3, 3)
        self.anchors = np.asarray(self.anchors, np.int64).reshape(-1)
        if len(self.colors) != len(self.vertices):
            raise TemplateError(f"accessory {self.name!r}: colors must be [N,3] like vertices")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise TemplateError(f"accessory {self.name!r}: faces index outside its vertices")
        if self.driver not in DRIVERS:
            raise TemplateError(f"accessory {self.name!r}: driver must be one of {DRIVERS}")

    def to_json(self) -> dict:
        """The small fields (the arrays go to ``arrays``)."""
        return {"name": self.name, "pivot": self.pivot.tolist(), "frame": self.frame.tolist(),
                "angle_per_weight": self.angle_per_weight, "driver": self.driver,
                "roughness": self.roughness}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"vertices": self.vertices, "faces": self.faces, "colors": self.colors,
                "anchors": self.anchors}

    @classmethod
    def from_parts(cls, meta: dict, arrays: dict[str, np.ndarray]) -> Accessory:
        return cls(meta["name"], arrays["vertices"], arrays["faces"], arrays["colors"],
                   meta["pivot"], meta["frame"], float(meta["angle_per_weight"]),
                   meta["driver"], arrays.get("anchors", np.zeros(0, np.int64)),
                   float(meta.get("roughness", 0.5)))

    def transformed(self, sim) -> Accessory:
        """A copy moved by a ``hew.fit.Similarity``."""
        return dataclasses.replace(self, vertices=sim.apply(self.vertices),
                                   pivot=sim.apply(self.pivot[None])[0],
                                   frame=sim.rotation @ self.frame)


# ----------------------------------------------------------------------------------------------
# Building


def uv_sphere_eye(centre: np.ndarray, radius: float, frame: np.ndarray | None = None,
                  segments: int = 32, rings: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An eyeball: ``(vertices [N,3], faces [M,3], colors [N,3])``, a UV sphere whose pole
    looks along ``frame``'s forward (third) column, with a ring of vertices doubled at the pupil
    and iris edges so that each face has one colour (pupil, iris or sclera)."""
    frame = np.eye(3) if frame is None else np.asarray(frame, np.float64)
    pupil = math.asin(PUPIL_RADIUS_FRACTION)
    iris = math.asin(IRIS_RADIUS_FRACTION)
    # polar angles from the front pole, as bands of (start, end, ring count, colour)
    bands = [(0.0, pupil, 2, "pupil"), (pupil, iris, 3, "iris"), (iris, math.pi, rings, "sclera")]
    pos, col, faces = [], [], []
    phi = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)

    def ring(theta: float, colour: str) -> int:
        start = len(pos)
        if theta <= 0.0 or theta >= math.pi:
            pos.append([0.0, 0.0, math.cos(theta)])
            col.append(ACCESSORY_COLOURS[colour])
            return start
        s = math.sin(theta)
        for p in phi:
            pos.append([s * math.cos(p), s * math.sin(p), math.cos(theta)])
            col.append(ACCESSORY_COLOURS[colour])
        return start

    k = np.arange(segments)
    for start_t, end_t, count, colour in bands:
        thetas = np.linspace(start_t, end_t, count + 1)
        prev = ring(float(thetas[0]), colour)
        prev_pole = thetas[0] <= 0.0
        for t in thetas[1:]:
            cur = ring(float(t), colour)
            cur_pole = t >= math.pi
            # triangles wound counter-clockwise seen from outside (theta grows away from +z)
            if prev_pole:
                faces += [[prev, cur + i, cur + (i + 1) % segments] for i in k]
            elif cur_pole:
                faces += [[prev + i, cur, prev + (i + 1) % segments] for i in k]
            else:
                for i in k:
                    a, b = prev + i, prev + (i + 1) % segments
                    c, d = cur + i, cur + (i + 1) % segments
                    faces += [[a, c, d], [a, d, b]]
            prev, prev_pole = cur, False
    unit = np.asarray(pos)
    vertices = np.asarray(centre, np.float64) + radius * unit @ frame.T
    return vertices, np.asarray(faces, np.int32), np.asarray(col)


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere ``(centre [3], radius)`` through ``points [N,3]``."""
    p = np.asarray(points, np.float64)
    a = np.c_[2 * p, np.ones(len(p))]
    sol = np.linalg.lstsq(a, (p * p).sum(1), rcond=None)[0]
    centre = sol[:3]
    return centre, float(math.sqrt(sol[3] + centre @ centre))


def jaw_hinge(vertices: np.ndarray, jaw_offsets: np.ndarray, fraction: float = 0.7
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """The jaw hinge of a ``jawOpen`` displacement field ``jaw_offsets [V,3]`` on ``vertices
    [V,3]``: ``(point [3], axis [3] unit, angle)`` with the moved vertices ~ the rest ones turned
    by ``angle`` radians about ``axis`` through ``point``. Fitted (rigid ``umeyama``) to the
    vertices moved at least ``fraction`` of the largest offset (the chin, whose motion is the
    jaw's; the lips' own shaping moves less). On MakeHuman, 0.7 (156 vertices) turns the lower
    teeth helper within 3.1 mm of where its own jawOpen target moves it (30 mm travel); 0.5
    gives 4.3 mm, 0.3 gives 7.9 mm."""
    from scipy.spatial.transform import Rotation

    from hew.fit import umeyama

    v = np.asarray(vertices, np.float64)
    off = np.asarray(jaw_offsets, np.float64)
    mag = np.linalg.norm(off, axis=1)
    if mag.max() <= 0:
        raise TemplateError("jawOpen moves no vertex: no jaw hinge to estimate")
    sel = mag >= fraction * mag.max()
    t = umeyama(v[sel], v[sel] + off[sel], with_scale=False)
    rotvec = Rotation.from_matrix(t.rotation).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-6:
        raise TemplateError("jawOpen does not turn the chin: no jaw hinge to estimate")
    axis = rotvec / angle
    # points fixed by the motion: (I - R) p = t (rank 2; the minimum-norm solution lies on the
    # axis), moved along the axis to the chin's centre
    point = np.linalg.lstsq(np.eye(3) - t.rotation, t.translation, rcond=None)[0]
    centre = v[sel].mean(0)
    point = point + axis * float(axis @ (centre - point))
    return point, axis, angle


def _frame_about(axis: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """An orthonormal frame [3,3] with ``axis`` as its first column, forward ~ third."""
    x = axis / np.linalg.norm(axis)
    z = forward - x * (x @ forward)
    z = z / np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], 1)


def makehuman_accessories(base: dict, vertices: np.ndarray,
                          faces: np.ndarray, part_of_face: np.ndarray, part_names: list[str],
                          jaw_offsets: np.ndarray, scale: float) -> list:
    """The eyes, teeth and tongue of the MakeHuman base mesh (``read_base_mesh``'s dict, its
    vertices times ``scale`` to the head's units), anchored to the head (``vertices [V,3]``,
    ``faces``, ``part_of_face``) and the jaw hinged by the head's ``jaw_offsets [V,3]``."""
    bv = base["vertices"] * scale
    groups = base["groups"]

    def group_vertices(name: str) -> np.ndarray:
        ids = np.unique(base["quads"][groups == name])
        if len(ids) == 0:
            raise TemplateError(f"makehuman: base.obj has no group {name!r}")
        return ids

    def part_vertices(names: list[str]) -> np.ndarray:
        mask = np.isin(part_of_face, [part_names.index(n) for n in names])
        return np.unique(faces[mask])

    out = []
    socket = part_vertices(["eye_sockets", "eyes"])
    # the lid margins: where the eyelids meet the closed socket (the eye opening's rim)
    rim = np.intersect1d(part_vertices(["eye_sockets"]), part_vertices(["eyes"]))
    for side, driver in (("l", "eye_left"), ("r", "eye_right")):
        centre, radius = fit_sphere(bv[group_vertices(f"helper-{side}-eye")])
        # The helper (radius 14.95 mm) bulges up to 2.8 mm through the lid margins; the eyeball
        # keeps the helper's centre and shrinks to rest just behind the nearest margin vertex
        # (the upper and lower lids; 11.9 mm, a human eye's 12), so that the lids lie on it.
        gap = np.linalg.norm(vertices[rim] - centre, axis=1)
        radius = min(radius, float(gap[gap < 2 * radius].min()) - RIM_CLEARANCE)
        vs, fs, cs = uv_sphere_eye(centre, radius)
        near = socket[np.linalg.norm(vertices[socket] - centre, axis=1) < 2.0 * radius]
        out.append(Accessory(f"eye_{side.upper()}", vs, fs, cs, centre, np.eye(3), 0.0, driver,
                             near, roughness=0.2))
    mouth = part_vertices(["mouth_interior", "lips"])
    hinge, axis, angle = jaw_hinge(vertices, jaw_offsets)
    jaw_frame = _frame_about(axis if axis[0] >= 0 else -axis, np.array([0.0, 0.0, 1.0]))
    jaw_angle = angle if axis[0] >= 0 else -angle
    for group, name, colour, driver in (
        ("helper-upper-teeth", "teeth_upper", "teeth", ""),
        ("helper-lower-teeth", "teeth_lower", "teeth", "jaw"),
        ("helper-tongue", "tongue", "tongue", "jaw"),
    ):
        ids = group_vertices(group)
        quads = base["quads"][groups == group]
        remap = np.full(len(bv), -1, np.int64)
        remap[ids] = np.arange(len(ids))
        q = remap[quads]
        tris = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        vs = bv[ids]
        cs = np.tile(ACCESSORY_COLOURS[colour], (len(vs), 1))
        pivot = hinge if driver == "jaw" else vs.mean(0)
        out.append(Accessory(name, vs, tris, cs, pivot, jaw_frame, jaw_angle if driver else 0.0,
                             driver, mouth, roughness=0.4))
    return out


EYE_SOCKET_RADII = 2.0  # an eye's anchors: the head vertices within this many eye radii
EYE_SOCKET_MIN_ANCHORS = 12  # ... and at least this many of the nearest


def eyeball_colours(vertices: np.ndarray, centre: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Per-vertex colours [N,3] of an eyeball mesh given by its source (FLAME's): pupil, iris or
    sclera by each vertex's angle from the ``forward`` axis through ``centre``, at the same
    fractions of the radius as ``uv_sphere_eye``'s rings."""
    d = np.asarray(vertices, np.float64) - centre
    cos = d @ (forward / np.linalg.norm(forward)) / np.maximum(np.linalg.norm(d, axis=1), 1e-30)
    out = np.tile(ACCESSORY_COLOURS["sclera"], (len(d), 1))
    out[cos >= math.cos(math.asin(IRIS_RADIUS_FRACTION))] = ACCESSORY_COLOURS["iris"]
    out[cos >= math.cos(math.asin(PUPIL_RADIUS_FRACTION))] = ACCESSORY_COLOURS["pupil"]
    return out


def eyeball_accessories(head_vertices: np.ndarray,
                        eyeballs: list[tuple[np.ndarray, np.ndarray]]) -> list[Accessory]:
    """Eyeballs that the template's source has as meshes of their own (FLAME's two closed
    components) as accessories: each ``(vertices [N,3], faces [M,3])`` becomes ``eye_L`` (the
    one on +x, the subject's left; driver ``eye_left``) or ``eye_R``, kept as the source has it,
    its pivot the centre of the sphere fitted to it (it turns about that), looking along +z
    (the template's front), coloured by ``eyeball_colours`` and anchored to the head vertices
    (``head_vertices [V,3]``) within ``EYE_SOCKET_RADII`` radii of its centre (the socket and
    lids; at least the ``EYE_SOCKET_MIN_ANCHORS`` nearest), as the MakeHuman eyes are."""
    if len(eyeballs) != 2:
        raise TemplateError(f"expected two eyeball meshes (left and right), got {len(eyeballs)}")
    head = np.asarray(head_vertices, np.float64)
    fitted = [fit_sphere(np.asarray(v, np.float64)) for v, _ in eyeballs]
    order = np.argsort([-c[0] for c, _ in fitted])  # +x first: the left eye
    out = []
    for k, (name, driver) in zip(order, (("eye_L", "eye_left"), ("eye_R", "eye_right")),
                                 strict=True):
        vertices, faces = eyeballs[k]
        centre, radius = fitted[k]
        gap = np.linalg.norm(head - centre, axis=1)
        near = np.flatnonzero(gap < EYE_SOCKET_RADII * radius)
        nearest = np.argsort(gap)[:EYE_SOCKET_MIN_ANCHORS]
        anchors = np.union1d(near, nearest)
        forward = np.array([0.0, 0.0, 1.0])
        out.append(Accessory(name, vertices, faces, eyeball_colours(vertices, centre, forward),
                             centre, np.eye(3), 0.0, driver, anchors, roughness=0.2))
    return out


# ----------------------------------------------------------------------------------------------
# Following the avatar


def place_accessories(template, vertices: np.ndarray,
                      blendshapes: dict[str, np.ndarray] | None = None) -> list:
    """``template.accessories`` moved onto a head with the template's topology and new
    ``vertices [V,3]``: each by the similarity ``robust_umeyama`` fits from the template's
    anchor vertices to the new ones. The jaw's parts take the hinge of ``blendshapes['jawOpen']``
    (the new head's own, e.g. transferred) when given, else the template's hinge moved."""
    from hew.fit import robust_umeyama

    v = np.asarray(vertices, np.float64)
    if v.shape != template.vertices.shape:
        raise TemplateError(f"vertices must be {template.vertices.shape}, got {v.shape}")
    jaw = None
    if blendshapes is not None and "jawOpen" in blendshapes:
        jaw = jaw_hinge(v, blendshapes["jawOpen"])
    placed = []
    for acc in template.accessories:
        if len(acc.anchors) < 3:
            raise TemplateError(f"accessory {acc.name!r} has {len(acc.anchors)} anchor vertices; "
                                "a similarity needs at least 3")
        sim, _ = robust_umeyama(template.vertices[acc.anchors], v[acc.anchors])
        moved = acc.transformed(sim)
        if acc.driver == "jaw" and jaw is not None:
            point, axis, angle = jaw
            sign = 1.0 if axis @ moved.frame[:, 0] >= 0 else -1.0
            moved = dataclasses.replace(
                moved, pivot=point, angle_per_weight=sign * angle,
                frame=_frame_about(sign * axis, moved.frame[:, 2]))
        placed.append(moved)
    return placed


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, np.float64) * angle).as_matrix()


def eye_angles_from_weights(weights: dict[str, float]) -> np.ndarray:
    """Eye angles ``[4]`` radians (left yaw, left pitch, right yaw, right pitch) of ARKit
    eyeLook weights by ``EYE_LOOK_DEGREES`` (yaw positive towards +x, the subject's left; pitch
    positive down, as ``hew.animate``'s head angles)."""
    w = {k: float(weights.get(k, 0.0)) for k in (
        "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeLookDownLeft",
        "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight", "eyeLookDownRight")}
    d = {k: math.radians(x) for k, x in EYE_LOOK_DEGREES.items()}
    # the left eye (+x side) looks out towards +x; the right eye looks in towards +x
    left_yaw = d["out"] * w["eyeLookOutLeft"] - d["in"] * w["eyeLookInLeft"]
    right_yaw = d["in"] * w["eyeLookInRight"] - d["out"] * w["eyeLookOutRight"]
    left_pitch = d["down"] * w["eyeLookDownLeft"] - d["up"] * w["eyeLookUpLeft"]
    right_pitch = d["down"] * w["eyeLookDownRight"] - d["up"] * w["eyeLookUpRight"]
    return np.array([left_yaw, left_pitch, right_yaw, right_pitch])


def accessory_rotations(accessories: list, weights: dict[str, float],
                        eye_angles: np.ndarray | None = None) -> list[np.ndarray]:
    """The world rotation [3,3] of each accessory about its pivot: eyes by ``eye_angles [4]``
    (radians, ``eye_angles_from_weights``'s order) or, when None, by the eyeLook ``weights``;
    the jaw's parts by ``weights['jawOpen']``; others unturned."""
    from hew.animate import _rotation_matrices

    angles = eye_angles_from_weights(weights) if eye_angles is None else np.asarray(eye_angles)
    jaw = float(weights.get("jawOpen", 0.0))
    out = []
    for acc in accessories:
        if acc.driver in ("eye_left", "eye_right"):
            k = 0 if acc.driver == "eye_left" else 2
            local = _rotation_matrices(np.array([[angles[k], angles[k + 1], 0.0]]))[0]
            out.append(acc.frame @ local @ acc.frame.T)
        elif acc.driver == "jaw":
            out.append(_axis_rotation(acc.frame[:, 0], jaw * acc.angle_per_weight))
        else:
            out.append(np.eye(3))
    return out


def pose_accessories(accessories: list, weights: dict[str, float],
                     eye_angles: np.ndarray | None = None) -> list[np.ndarray]:
    """Posed vertices [N_i,3] of each accessory (see ``accessory_rotations``)."""
    rots = accessory_rotations(accessories, weights, eye_angles)
    return [(a.vertices - a.pivot) @ r.T + a.pivot for a, r in zip(accessories, rots, strict=True)]


# ----------------------------------------------------------------------------------------------
# GLB (called by ``hew.mesh.io.write_glb`` / ``read_glb_template``)

GLB_EXTRAS_KEY = "hew_accessory"


def _quaternions(rotations: np.ndarray) -> np.ndarray:
    """Unit quaternions [T,4] (x, y, z, w) of ``rotations [T,3,3]``, consecutive ones on the same
    side (q ~ -q) so that linear keys turn the short way."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(rotations).as_quat()
    for k in range(1, len(q)):
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    return q


def add_accessories_glb(g, gltf: dict, accessories: list, skin) -> list[int]:
    """Append each accessory to a GLB being written (``g``: ``hew.mesh.io``'s builder): its own mesh
    and material (eyes: per-vertex ``COLOR_0`` over a white base; teeth and tongue: a base
    colour) on a node at its pivot (a child of the skin's ``head`` joint when there is one, so
    that head turns carry it; else a scene root) whose rotation turns it about the pivot. The
    node's ``extras`` keep what ``accessories_from_glb`` needs. Returns the node indices."""
    import trimesh

    head = None
    if skin is not None and "head" in skin.joint_names:
        j = skin.joint_names.index("head")
        head = 1 + j  # write_glb puts the joints right after the head's mesh node
        origin = skin.joint_positions[j]
    else:
        origin = np.zeros(3)
    nodes = []
    gltf.setdefault("meshes", [])
    for acc in accessories:
        local = acc.vertices - acc.pivot
        normals = trimesh.Trimesh(acc.vertices, acc.faces, process=False).vertex_normals
        one_colour = bool(np.all(acc.colors == acc.colors[0]))
        attributes = {"POSITION": g.accessor(local.astype(np.float32), "VEC3", bounds=True),
                      "NORMAL": g.accessor(np.asarray(normals, np.float32), "VEC3")}
        base = [1.0, 1.0, 1.0, 1.0]
        if one_colour:
            base = [float(c) for c in acc.colors[0]] + [1.0]
        else:
            attributes["COLOR_0"] = g.accessor(acc.colors.astype(np.float32), "VEC3")
        gltf["materials"].append({
            "name": acc.name,
            "pbrMetallicRoughness": {"baseColorFactor": base, "metallicFactor": 0.0,
                                     "roughnessFactor": float(acc.roughness)},
            # the helper teeth and tongue are open shells seen from inside the mouth too
            "doubleSided": acc.driver not in ("eye_left", "eye_right"),
        })
        primitive = {"attributes": attributes, "mode": 4,
                     "indices": g.accessor(acc.faces.reshape(-1).astype(np.uint32), "SCALAR",
                                           target=34963),
                     "material": len(gltf["materials"]) - 1}
        gltf["meshes"].append({"name": acc.name, "primitives": [primitive]})
        extras = {**acc.to_json(), "anchors": acc.anchors.tolist()}
        node = {"name": acc.name, "mesh": len(gltf["meshes"]) - 1,
                "translation": [float(x) for x in acc.pivot - origin],
                "extras": {GLB_EXTRAS_KEY: extras}}
        gltf["nodes"].append(node)
        index = len(gltf["nodes"]) - 1
        if head is not None:
            gltf["nodes"][head].setdefault("children", []).append(index)
        else:
            gltf["scenes"][0]["nodes"].append(index)
        nodes.append(index)
    return nodes


def accessory_animation_glb(g, animation: dict, accessories: list, nodes: list[int],
                            names: list[str], weights: np.ndarray,
                            eye_angles: np.ndarray | None) -> None:
    """Add rotation channels to a glTF ``animation`` (its first sampler's input are the key
    times): each driven accessory's node turned at every key by the morph ``weights [T,K]``
    (targets ``names``) and ``eye_angles [T,4]`` (radians, see ``accessory_rotations``)."""
    times = animation["samplers"][0]["input"]
    rots = [accessory_rotations(accessories, dict(zip(names, w.tolist(), strict=True)),
                                None if eye_angles is None else eye_angles[t])
            for t, w in enumerate(np.asarray(weights, np.float64))]
    for k, (acc, node) in enumerate(zip(accessories, nodes, strict=True)):
        if not acc.driver:
            continue
        q = _quaternions(np.stack([r[k] for r in rots]))
        animation["samplers"].append({"input": times, "interpolation": "LINEAR",
                                      "output": g.accessor(q.astype(np.float32), "VEC4",
                                                           target=None)})
        animation["channels"].append({"sampler": len(animation["samplers"]) - 1,
                                      "target": {"node": node, "path": "rotation"}})


def accessories_from_glb(gltf: dict, blob: bytes) -> list:
    """The accessories ``add_accessories_glb`` wrote into a GLB (in their rest pose)."""
    from hew.mesh.io import glb_accessor

    out = []
    for node in gltf.get("nodes", []):
        meta = node.get("extras", {}).get(GLB_EXTRAS_KEY)
        if meta is None or "mesh" not in node:
            continue
        prim = gltf["meshes"][node["mesh"]]["primitives"][0]
        attrs = prim["attributes"]
        pivot = np.asarray(meta["pivot"], np.float64)
        vertices = glb_accessor(gltf, blob, attrs["POSITION"]).astype(np.float64) + pivot
        faces = glb_accessor(gltf, blob, prim["indices"]).reshape(-1, 3)
        if "COLOR_0" in attrs:
            colors = glb_accessor(gltf, blob, attrs["COLOR_0"])[:, :3].astype(np.float64)
        else:
            base = gltf["materials"][prim["material"]]["pbrMetallicRoughness"]["baseColorFactor"]
            colors = np.tile(np.asarray(base[:3], np.float64), (len(vertices), 1))
        out.append(Accessory.from_parts(meta, {"vertices": vertices, "faces": faces,
                                               "colors": colors,
                                               "anchors": np.asarray(meta.get("anchors", []))}))
    return out


# ----------------------------------------------------------------------------------------------
# Display: the head and its accessories as one textured mesh for the renderer

SWATCH = 8  # texels a side of each colour swatch in the display atlas


def display_mesh(vertices: np.ndarray, faces: np.ndarray, parts: list, *, uv=None,
                 uv_faces=None, texture=None, grey: float = 0.8) -> dict[str, np.ndarray]:
    """The head (``vertices [V,3]`` or ``[B,V,3]``, ``faces``, its ``uv``/``uv_faces``/
    ``texture`` or a uniform ``grey``) and ``parts``, a list of ``(vertices [N,3] or [B,N,3],
    faces [M,3], colors [N,3])``, concatenated for display only: returns ``vertices``,
    ``faces``, ``uv``, ``uv_faces`` and a float ``texture`` that is the head's texture with a
    strip of colour swatches below it (each accessory face samples its colour's swatch)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if texture is None or uv is None:
        tex = np.full((SWATCH, SWATCH, 3), grey, np.float32)
        uv = np.full((1, 2), 0.5)
        uv_faces = np.zeros_like(f)
    else:
        tex = np.asarray(texture)
        tex = tex.astype(np.float32) / 255.0 if tex.dtype == np.uint8 else tex.astype(np.float32)
        tex = tex[..., :3]
    palette: list[tuple] = []
    face_colour = []
    for _, pf, pc in parts:
        first = np.asarray(pc, np.float64)[np.asarray(pf, np.int64)[:, 0]]
        keys = [tuple(np.round(c, 4)) for c in first]
        for key in keys:
            if key not in palette:
                palette.append(key)
        face_colour.append(np.array([palette.index(k) for k in keys], np.int64))
    h, w = tex.shape[:2]
    width = max(w, SWATCH * max(len(palette), 1))
    atlas = np.full((h + SWATCH, width, 3), grey, np.float32)
    atlas[:h, :w] = tex
    for k, c in enumerate(palette):
        atlas[h:, k * SWATCH:(k + 1) * SWATCH] = c
    # uv runs up (row 0 is the image top): the head keeps its texels in the top h rows
    head_uv = np.stack([np.asarray(uv)[:, 0] * w / width,
                        (SWATCH + np.asarray(uv)[:, 1] * h) / (h + SWATCH)], 1)
    swatch_uv = np.stack([(np.arange(len(palette)) + 0.5) * SWATCH / width,
                          np.full(len(palette), 0.5 * SWATCH / (h + SWATCH))], 1)
    all_v, all_f, all_uf = [v], [f], [np.asarray(uv_faces, np.int64)]
    offset = v.shape[-2]
    for (pv, pf, _), fc in zip(parts, face_colour, strict=True):
        pv = np.asarray(pv, np.float64)
        if v.ndim == 3 and pv.ndim == 2:
            pv = np.broadcast_to(pv, (v.shape[0], *pv.shape))
        all_v.append(pv)
        all_f.append(np.asarray(pf, np.int64) + offset)
        all_uf.append(np.repeat((len(head_uv) + fc)[:, None], 3, 1))
        offset += pv.shape[-2]
    return {"vertices": np.concatenate(all_v, axis=-2), "faces": np.concatenate(all_f),
            "uv": np.concatenate([head_uv, swatch_uv]), "uv_faces": np.concatenate(all_uf),
            "texture": atlas}


def display_parts(accessories: list, posed: list[np.ndarray] | None = None) -> list[tuple]:
    """``(vertices, faces, colors)`` of each accessory for ``display_mesh`` /
    ``hew.run.outputs.shaded_views``: rest positions, or ``posed`` ones (``pose_accessories``)."""
    vs = [a.vertices for a in accessories] if posed is None else posed
    return [(v, a.faces, a.colors) for v, a in zip(vs, accessories, strict=True)]


# ----------------------------------------------------------------------------------------------
# OBJ

COLOUR_NAMES = {tuple(np.round(c, 4)): name for name, c in ACCESSORY_COLOURS.items()}


def write_accessories_obj(accessories: list, path, vertices: list[np.ndarray] | None = None
                          ) -> list:
    """``path`` (.obj) with one object per accessory (``o eye_L`` ...) and a .mtl beside it with
    one material per colour (sclera, iris, pupil, teeth, tongue; faces grouped by colour, as
    OBJ has no standard vertex colours). ``vertices`` replaces the rest positions (posed).
    A file of its own beside the head's OBJ, so that the head's vertex order stays the
    template's. Returns the written paths."""
    from pathlib import Path

    path = Path(path)
    mtl = path.with_suffix(".mtl")
    colours: dict[tuple, str] = {}
    lines = [f"# hew accessories: {', '.join(a.name for a in accessories)}",
             f"mtllib {mtl.name}"]
    offset = 1
    for k, acc in enumerate(accessories):
        v = acc.vertices if vertices is None else np.asarray(vertices[k], np.float64)
        lines.append(f"o {acc.name}")
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
        face_colour = [tuple(np.round(c, 4)) for c in acc.colors[acc.faces[:, 0]]]
        for key in dict.fromkeys(face_colour):
            name = colours.setdefault(key, COLOUR_NAMES.get(key, f"colour{len(colours)}"))
            lines.append(f"usemtl {name}")
            rows = acc.faces[[c == key for c in face_colour]] + offset
            lines += [f"f {a} {b} {c}" for a, b, c in rows]
        offset += len(v)
    path.write_text("\n".join(lines) + "\n")
    mtl.write_text("".join(f"newmtl {name}\nKa 0 0 0\nKd {c[0]:.4g} {c[1]:.4g} {c[2]:.4g}\n"
                           "Ks 0 0 0\nd 1\nillum 1\n" for c, name in colours.items()))
    return [path, mtl]


def drop_glb_accessories(scene, path):
    """A trimesh ``Scene`` loaded from the GLB ``path`` without the accessories' meshes that
    ``add_accessories_glb`` wrote (the nodes marked in their extras), so that readers wanting
    the one head mesh get it. Other scenes come back unchanged."""
    from pathlib import Path

    from hew.mesh.io import read_glb

    if Path(path).suffix.lower() != ".glb" or not hasattr(scene, "geometry"):
        return scene
    try:
        gltf, _ = read_glb(path)
    except (OSError, ValueError):
        return scene  # trimesh read it; what it is not, the caller says
    meshes = gltf.get("meshes", [])
    names = {meshes[n["mesh"]].get("name") for n in gltf.get("nodes", [])
             if GLB_EXTRAS_KEY in n.get("extras", {}) and n.get("mesh", -1) < len(meshes)}
    for name in names:
        if name in scene.geometry:
            scene.delete_geometry(name)
    return scene
