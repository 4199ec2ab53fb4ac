"""Make ``hew/data/makehuman_landmarks.json``: the 468 MediaPipe Face Mesh landmarks (and the
two pupils 468/473) placed on the built-in MakeHuman head.

Registration, in three steps:
1. anchors found on the head from its own structure: the eye corners (extreme points of each
   eyelid margin, the loop between the eyelids and the eye sockets), the mouth corners
   (extremes of the loop between the lips and the mouth interior) and the nose tip (the most
   forward midline vertex of the nose part); the same landmarks of MediaPipe's canonical face
   (``shared/reference/mediapipe_canonical_face_vertices.obj``, centimetres) are fitted to them
   by a least-squares 2D affine map of (x, y) (the face looks along +z in both);
2. every canonical landmark, mapped, is projected onto the head along -z (the front-most hit);
3. the eye contours (16 per eye) and the inner lip contour (20) are snapped onto the eyelid
   margins and the mouth opening at the canonical contour's arc-length fractions between the
   corners, so they lie exactly on the openings the ControlNet condition outlines.

The pupils are not surface points (the eyes are holes): they are stored as the centroid of
their eye contour. The table stores MakeHuman base-mesh vertex ids of the triangle and the
barycentric weights, so it does not depend on the builder's face order.

Run: ``python tools/make_makehuman_landmarks.py [--canonical PATH] [--out PATH]``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hew.templates.makehuman import LANDMARK_TABLE, build_makehuman_head

ROOT = Path(__file__).resolve().parent.parent
CANONICAL = ROOT.parent / "shared" / "reference" / "mediapipe_canonical_face_vertices.obj"

# Eye contours, corner to corner (MediaPipe FACEMESH_*_EYE order), and the inner lips.
RIGHT_EYE_UPPER = [33, 246, 161, 160, 159, 158, 157, 173, 133]
RIGHT_EYE_LOWER = [33, 7, 163, 144, 145, 153, 154, 155, 133]
LEFT_EYE_UPPER = [263, 466, 388, 387, 386, 385, 384, 398, 362]
LEFT_EYE_LOWER = [263, 249, 390, 373, 374, 380, 381, 382, 362]
INNER_LIP_UPPER = [78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308]
INNER_LIP_LOWER = [78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308]
NOSE_TIP = 4
CHIN = 152
RIGHT_PUPIL, LEFT_PUPIL = 468, 473


def read_canonical(path: Path) -> np.ndarray:
    pts = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.asarray(pts, dtype=np.float64)


def opening_loop(template, inside_parts: list[str], side: float | None) -> np.ndarray:
    """Boundary edges between faces in ``inside_parts`` and the rest, on one side (sign of x)
    or all; returned as an ordered closed vertex loop."""
    inside = template.part_mask(inside_parts)
    f = template.faces.astype(np.int64)
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    owner = np.tile(np.arange(len(f)), 3)
    key = {}
    for (a, b), o in zip(half.tolist(), owner.tolist(), strict=True):
        key[(a, b)] = o
    edges = []
    for (a, b), o in key.items():
        other = key.get((b, a))
        if other is not None and not inside[o] and inside[other]:
            edges.append((a, b))  # oriented as the outside (lid/lip) face sees it
    v = template.vertices
    if side is not None:
        edges = [(a, b) for a, b in edges if np.sign(v[a, 0] + v[b, 0]) == side]
    nxt = {a: b for a, b in edges}
    start = edges[0][0]
    loop = [start]
    while nxt[loop[-1]] != start:
        loop.append(nxt[loop[-1]])
        if len(loop) > len(edges):
            raise RuntimeError("opening boundary is not a single loop")
    return np.asarray(loop)


def arc_points(
    v: np.ndarray, path: np.ndarray, fractions: np.ndarray
) -> list[tuple[int, int, float]]:
    """Points at arc-length ``fractions`` along the vertex path: (vertex a, vertex b, t)."""
    seg = np.linalg.norm(np.diff(v[path], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    out = []
    for s in fractions:
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        t = (s - cum[k]) / max(cum[k + 1] - cum[k], 1e-12)
        out.append((int(path[k]), int(path[k + 1]), float(np.clip(t, 0, 1))))
    return out


def split_at_corners(loop: np.ndarray, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """The two paths of a closed loop from position i to position j."""
    n = len(loop)
    a = [loop[(i + k) % n] for k in range(((j - i) % n) + 1)]
    b = [loop[(i - k) % n] for k in range(((i - j) % n) + 1)]
    return np.asarray(a), np.asarray(b)


def canonical_fractions(c: np.ndarray, ids: list[int]) -> np.ndarray:
    seg = np.linalg.norm(np.diff(c[ids][:, :2], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--canonical", type=Path, default=CANONICAL)
    ap.add_argument("--out", type=Path, default=LANDMARK_TABLE)
    args = ap.parse_args()

    t = build_makehuman_head(with_landmarks=False)
    v, f = t.vertices, t.faces.astype(np.int64)
    canon = read_canonical(args.canonical)
    if canon.shape != (468, 3):
        raise SystemExit(f"{args.canonical}: expected 468 vertices, got {canon.shape}")

    # 1. anchors
    eye_loop = {s: opening_loop(t, ["eye_sockets"], s) for s in (-1.0, 1.0)}
    mouth_loop = opening_loop(t, ["mouth_interior"], None)
    corners = {}
    for s, loop in eye_loop.items():
        outer = loop[np.argmax(np.abs(v[loop, 0]))]
        inner = loop[np.argmin(np.abs(v[loop, 0]))]
        if s > 0:
            corners[263], corners[362] = outer, inner
        else:
            corners[33], corners[133] = outer, inner
    corners[291] = mouth_loop[np.argmax(v[mouth_loop, 0])]
    corners[61] = mouth_loop[np.argmin(v[mouth_loop, 0])]
    midline = np.flatnonzero(t.mirror == np.arange(len(v)))
    nose_faces = t.part_mask("nose")
    nose_vertices = np.intersect1d(midline, np.unique(f[nose_faces]))
    anchors = dict(corners)
    anchors[NOSE_TIP] = nose_vertices[np.argmax(v[nose_vertices, 2])]
    # The chin (MediaPipe 152, on the jaw's underside edge): the midline vertex below the mouth
    # whose normal points most nearly 45 degrees down and forward.
    import trimesh

    normals = trimesh.Trimesh(v, f, process=False).vertex_normals
    below = midline[(v[midline, 1] < v[corners[61], 1]) & (v[midline, 2] > 0)]
    anchors[CHIN] = below[np.argmax(normals[below] @ np.array([0.0, -0.7071, 0.7071]))]
    ids = sorted(anchors)
    src = np.c_[canon[ids, :2], np.ones(len(ids))]
    dst = v[[anchors[i] for i in ids], :2]
    affine, *_ = np.linalg.lstsq(src, dst, rcond=None)  # [3,2]
    mapped = np.c_[canon[:, :2], np.ones(len(canon))] @ affine
    residual = np.linalg.norm(src @ affine - dst, axis=1)
    print(f"anchors {ids}, fit residuals (mm): {np.round(residual * 1000, 2).tolist()}")

    # 2. project along -z onto the head, front-most hit
    # (brute force: 468 rays x 8k triangles, a 2D point-in-triangle test in x, y)
    a, b, c = (v[f[:, i]] for i in range(3))
    hit_face = np.full(len(mapped), -1)
    hit_point = np.zeros((len(mapped), 3))
    for k, (x, y) in enumerate(mapped):
        d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = ((b[:, 1] - c[:, 1]) * (x - c[:, 0]) + (c[:, 0] - b[:, 0]) * (y - c[:, 1])) / d
            l2 = ((c[:, 1] - a[:, 1]) * (x - c[:, 0]) + (a[:, 0] - c[:, 0]) * (y - c[:, 1])) / d
        l3 = 1 - l1 - l2
        inside = (l1 >= 0) & (l2 >= 0) & (l3 >= 0) & np.isfinite(l1) & np.isfinite(l2)
        if not inside.any():
            continue
        z = l1 * a[:, 2] + l2 * b[:, 2] + l3 * c[:, 2]
        z = np.where(inside, z, -np.inf)
        best = int(np.argmax(z))
        hit_face[k] = best
        hit_point[k] = [x, y, z[best]]
    # Rays beside the head's outline (the canonical jaw is wider than MakeHuman's): the nearest
    # vertex in x, y among front-facing faces, i.e. onto the outline.
    normal = np.cross(b - a, c - a)
    front = np.flatnonzero(normal[:, 2] > 0)
    front_vertices = np.unique(f[front])
    missed = np.flatnonzero(hit_face < 0)
    print(
        f"{len(missed)} landmarks outside the head's frontal outline snapped onto it: "
        f"{missed.tolist()}"
    )
    for k in missed:
        d2 = ((v[front_vertices, :2] - mapped[k]) ** 2).sum(1)
        near = front_vertices[np.argmin(d2)]
        face = front[np.flatnonzero((f[front] == near).any(1))[0]]
        hit_face[k], hit_point[k] = face, v[near]
    entries: dict[int, dict] = {}

    def surface_entry(face: int, point: np.ndarray) -> dict:
        a, b, c = v[f[face]]
        m = np.stack([b - a, c - a], 1)
        uv, *_ = np.linalg.lstsq(m, point - a, rcond=None)
        bary = np.clip([1 - uv.sum(), uv[0], uv[1]], 0, 1)
        bary = bary / bary.sum()
        return {"source_vertices": t.source_vertex[f[face]].tolist(), "barycentric": bary.tolist()}

    for k in range(len(canon)):
        entries[k] = surface_entry(hit_face[k], hit_point[k])

    # 3. snap eye and inner-lip contours onto the openings
    edge_face = {}
    for fi, face in enumerate(f.tolist()):
        for i in range(3):
            edge_face[(face[i], face[(i + 1) % 3])] = fi
    outside = ~t.part_mask(["eye_sockets", "mouth_interior"])

    def edge_entry(a: int, b: int, s: float) -> dict:
        fi = edge_face.get((a, b), edge_face.get((b, a)))
        if not outside[fi]:
            fi = edge_face.get((b, a))
        return surface_entry(fi, (1 - s) * v[a] + s * v[b])

    def snap(
        loop: np.ndarray, c_start: int, c_end: int, upper: list[int], lower: list[int]
    ) -> None:
        i = int(np.flatnonzero(loop == anchors.get(c_start, corners.get(c_start)))[0])
        j = int(np.flatnonzero(loop == anchors.get(c_end, corners.get(c_end)))[0])
        p1, p2 = split_at_corners(loop, i, j)
        up, low = (p1, p2) if v[p1, 1].mean() > v[p2, 1].mean() else (p2, p1)
        for ids_, path in ((upper, up), (lower, low)):
            for lid, (a, b, s) in zip(
                ids_, arc_points(v, path, canonical_fractions(canon, ids_)), strict=True
            ):
                entries[lid] = edge_entry(a, b, s)

    snap(eye_loop[-1.0], 33, 133, RIGHT_EYE_UPPER, RIGHT_EYE_LOWER)
    snap(eye_loop[1.0], 263, 362, LEFT_EYE_UPPER, LEFT_EYE_LOWER)
    snap(
        mouth_loop,
        78 if 78 in anchors else 61,
        308 if 308 in anchors else 291,
        INNER_LIP_UPPER,
        INNER_LIP_LOWER,
    )

    right_contour = sorted(set(RIGHT_EYE_UPPER + RIGHT_EYE_LOWER))
    left_contour = sorted(set(LEFT_EYE_UPPER + LEFT_EYE_LOWER))
    table = {
        "description": "MediaPipe Face Mesh landmarks on the hew 'makehuman' head; made by "
        "tools/make_makehuman_landmarks.py (see its docstring). source_vertices are MakeHuman "
        "HM08 base.obj vertex ids (0-based) of the triangle; barycentric their weights.",
        "landmarks": [{"id": k, **entries[k]} for k in range(len(canon))]
        + [
            {"id": RIGHT_PUPIL, "source_vertices": None},
            {"id": LEFT_PUPIL, "source_vertices": None},
        ],
        "centroid_of": {str(RIGHT_PUPIL): right_contour, str(LEFT_PUPIL): left_contour},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(table, indent=0) + "\n")
    print(f"wrote {args.out}: {len(table['landmarks'])} landmarks")


if __name__ == "__main__":
    main()
