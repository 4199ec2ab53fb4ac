"""Make ``hew/data/makehuman_landmarks.json``: the 468 MediaPipe Face Mesh landmarks (and the
two pupils 468/473) on the built-in MakeHuman head, found by MediaPipe on the head's own renders.

1. ``hew.landmarks.detect_mesh``: shaded renders lit from the camera, a spread of views around
   the face, every 2D landmark lifted onto the surface through the rasterizer, the views fused
   per landmark (median, outliers rejected);
2. mirror symmetry: each landmark and its mirror partner (MediaPipe's canonical face mirrored
   in x, ``shared/reference/mediapipe_canonical_face_vertices.obj``) are averaged through the
   head's mirror map and snapped back onto the surface (the head is symmetric; this halves
   the detection noise across the midline);
3. the eye contours (16 per eye) and the inner lip contour (20) are snapped onto the eyelid
   margins and the mouth opening (the nearest point of the opening's boundary loop): the eyes
   and the mouth are holes, where a ray through a detected contour point can pass the lid and
   hit the socket behind it, and the ControlNet condition outlines exactly these openings.

The pupils are not surface points (the eyes are holes): they are stored as the centroid of
their eye contour. The table stores MakeHuman base-mesh vertex ids of the triangle and the
barycentric weights, so it does not depend on the builder's face order.

After writing, the table is checked against a fresh detection (``--check`` checks the committed
table alone): ``hew.landmarks.face_check`` (a detection on front and +-45 degree renders
against the table's projection, pixels and fraction of the interocular distance) and the
ControlNet condition drawn for a front and a back view (``hew.landmarks.condition_check``).

Run: ``python tools/make_makehuman_landmarks.py [--canonical PATH] [--out PATH] [--check]``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hew.templates.makehuman import LANDMARK_TABLE, build_makehuman_head

ROOT = Path(__file__).resolve().parent.parent
CANONICAL = ROOT.parent / "shared" / "reference" / "mediapipe_canonical_face_vertices.obj"

RIGHT_EYE = [33, 246, 161, 160, 159, 158, 157, 173, 133, 7, 163, 144, 145, 153, 154, 155]
LEFT_EYE = [263, 466, 388, 387, 386, 385, 384, 398, 362, 249, 390, 373, 374, 380, 381, 382]
INNER_LIPS = [78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 95, 88, 178, 87, 14, 317, 402,
              318, 324]  # fmt: skip
RIGHT_PUPIL, LEFT_PUPIL = 468, 473


def read_canonical(path: Path) -> np.ndarray:
    pts = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.asarray(pts, dtype=np.float64)


def mirror_ids(canon: np.ndarray) -> np.ndarray:
    """MediaPipe id of each landmark's mirror partner [468] (itself on the midline): the
    nearest canonical landmark to its x-mirrored position."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(canon).query(canon * [-1.0, 1.0, 1.0])
    return np.asarray(idx)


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


def nearest_on_loop(v: np.ndarray, loop: np.ndarray, points: np.ndarray
                    ) -> list[tuple[int, int, float]]:
    """The nearest point of a closed vertex loop to each point: (vertex a, vertex b, t)."""
    a, b = v[loop], v[np.roll(loop, -1)]
    out = []
    for p in points:
        e = b - a
        t = np.clip(((p - a) * e).sum(1) / np.maximum((e * e).sum(1), 1e-300), 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * e - p, axis=1)
        k = int(np.argmin(d))
        out.append((int(loop[k]), int(np.roll(loop, -1)[k]), float(t[k])))
    return out


def make_table(canonical: Path) -> dict:
    from hew.landmarks.mesh import detect_mesh

    t = build_makehuman_head(with_landmarks=False)
    v, f = t.vertices, t.faces.astype(np.int64)
    canon = read_canonical(canonical)
    if canon.shape != (468, 3):
        raise SystemExit(f"{canonical}: expected 468 vertices, got {canon.shape}")
    # 1. detection (the built-in head faces +z, +y up: no sweep needed)
    found = detect_mesh(v, f, front=np.array([0.0, 0.0, 1.0]), up=np.array([0.0, 1.0, 0.0]),
                        what="the makehuman head")
    if not set(range(468)) <= set(found.ids.tolist()):
        raise SystemExit(f"detection placed only {len(found.ids)} landmarks")
    row = {int(i): k for k, i in enumerate(found.ids)}
    p = np.stack([found.positions[row[i]] for i in range(468)])
    print(f"detected in {found.views} of {found.views_tried} views, confidence "
          f"{found.confidence:.2f}; spread median {np.nanmedian(found.spread) * 1000:.2f} mm")
    # 2. symmetry: average each landmark with its partner's mirror image (x -> -x: the head is
    # symmetric about x = 0), then back onto the surface
    partner = mirror_ids(canon)
    p = 0.5 * (p + p[partner] * [-1.0, 1.0, 1.0])
    from hew.fit.align import _closest_points
    from hew.landmarks.mesh import _barycentric

    _, face, p = _closest_points(p, v, f)
    entries = {}

    def entry(face_id: int, point: np.ndarray) -> dict:
        a, b, c = v[f[face_id]]
        bary = _barycentric(point[None], a[None], b[None], c[None])[0]
        return {"source_vertices": t.source_vertex[f[face_id]].tolist(),
                "barycentric": bary.tolist()}

    for k in range(468):
        entries[k] = entry(int(face[k]), p[k])
    # 3. eye and inner-lip contours onto the openings' boundaries
    edge_face = {}
    for fi, tri in enumerate(f.tolist()):
        for i in range(3):
            edge_face[(tri[i], tri[(i + 1) % 3])] = fi
    outside = ~t.part_mask(["eye_sockets", "mouth_interior"])
    for ids, loop in ((RIGHT_EYE, opening_loop(t, ["eye_sockets"], -1.0)),
                      (LEFT_EYE, opening_loop(t, ["eye_sockets"], 1.0)),
                      (INNER_LIPS, opening_loop(t, ["mouth_interior"], None))):
        for lid, (a, b, s) in zip(ids, nearest_on_loop(v, loop, p[ids]), strict=True):
            fi = edge_face.get((a, b), edge_face.get((b, a)))
            if not outside[fi]:
                fi = edge_face.get((b, a))
            entries[lid] = entry(fi, (1 - s) * v[a] + s * v[b])
    return {
        "description": "MediaPipe Face Mesh landmarks on the hew 'makehuman' head; made by "
        "tools/make_makehuman_landmarks.py (MediaPipe on the head's own renders; see its "
        "docstring). source_vertices are MakeHuman HM08 base.obj vertex ids (0-based) of the "
        "triangle; barycentric their weights.",
        "landmarks": [{"id": k, **entries[k]} for k in range(468)]
        + [{"id": RIGHT_PUPIL, "source_vertices": None},
           {"id": LEFT_PUPIL, "source_vertices": None}],
        "centroid_of": {str(RIGHT_PUPIL): sorted(RIGHT_EYE), str(LEFT_PUPIL): sorted(LEFT_EYE)},
    }


def check(path: Path) -> dict:
    from hew.landmarks.mesh import condition_check, face_check
    from hew.templates.makehuman import load_landmark_table

    t = build_makehuman_head(with_landmarks=False)
    t.landmarks = load_landmark_table(t, path)
    return {"face_check": face_check(t), "condition": condition_check(t)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--canonical", type=Path, default=CANONICAL)
    ap.add_argument("--out", type=Path, default=LANDMARK_TABLE)
    ap.add_argument("--check", action="store_true", help="only check the table at --out")
    args = ap.parse_args()
    if not args.check:
        table = make_table(args.canonical)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(table, indent=0) + "\n")
        print(f"wrote {args.out}: {len(table['landmarks'])} landmarks")
    print(json.dumps(check(args.out), indent=1))


if __name__ == "__main__":
    main()
