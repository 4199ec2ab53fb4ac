"""Self-intersection benchmark: hew's Warp BVH test (``hew.mesh.quality.self_intersections``)
against libigl/CGAL's ``remesh_self_intersections(detect_only=True)`` on meshes of about 6k and 100k
triangles, clean and self-intersecting.

    python bench/metrics.py [--device cpu|cuda] [--sizes 6000 100000] [--json out.json]

Meshes: "spheres" are two interpenetrating ellipsoids (a ring of intersecting faces where they
cross); "crumpled" is one ellipsoid with vertex noise of about one edge length (folds everywhere:
the worst case, many candidate pairs). Times are medians over ``--repeats`` runs in milliseconds,
end to end from numpy arrays to the face mask (upload, face boxes, BVH build, queries and tests,
download); the first call (kernel compile) is not timed. "agree" checks that both found the same
faces and pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import igl.copyleft.cgal as igl_cgal
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew.bench.timing import median_ms  # noqa: E402
from hew.device import resolve_device  # noqa: E402
from hew.mesh.quality import self_intersections  # noqa: E402


def ellipsoid(num_faces: int, center=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    n = max(4, int(round(np.sqrt(num_faces / 4))))  # uv_sphere(count=[n, n]) has ~4 n^2 faces
    m = trimesh.creation.uv_sphere(radius=1.0, count=[n, n])
    return m.vertices * [0.9, 1.2, 1.0] + np.asarray(center), np.asarray(m.faces)


def meshes(num_faces: int, rng) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    a = ellipsoid(num_faces // 2)
    b = ellipsoid(num_faces // 2, center=(1.1, 0.2, 0.1))
    spheres = (np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1] + len(a[0])]))
    v, f = ellipsoid(num_faces)
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    crumpled = (v + rng.normal(scale=0.7 * edge, size=v.shape), f)
    return {"spheres": spheres, "crumpled": crumpled}


def timed(fn, repeats: int) -> tuple[float, object]:
    result = fn()  # warm-up: kernel compile, BVH code paths (and the result to report)
    return median_ms(fn, repeats=repeats), result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", type=int, nargs="+", default=[6000, 100000])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-libigl", action="store_true", help="skip the libigl reference")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    dev = resolve_device(args.device)
    rng = np.random.default_rng(0)
    rows = []
    print(f"{'mesh':<10} {'faces':>8} {'hit faces':>10} {'hew ms':>9} {'libigl ms':>10} agree")
    for size in args.sizes:
        for name, (V, F) in meshes(size, rng).items():
            ms, ours = timed(lambda V=V, F=F: self_intersections(V, F, dev), args.repeats)
            row = {
                "mesh": name,
                "faces": int(len(F)),
                "device": dev.alias,
                "hew_ms": ms,
                "faces_hit": int(ours.face_mask.sum()),
                "pairs": ours.num_pairs,
                "ratio": ours.ratio,
            }
            if not args.no_libigl:
                Vd, Fd = np.asarray(V, np.float64), np.asarray(F, np.int64)
                libigl_ms, ref = timed(
                    lambda Vd=Vd, Fd=Fd: igl_cgal.remesh_self_intersections(
                        Vd, Fd, detect_only=True
                    ),
                    max(1, args.repeats // 2),
                )
                IF = ref[2]
                mask = np.zeros(len(F), dtype=bool)
                mask[np.unique(IF)] = True
                row.update(
                    libigl_ms=libigl_ms,
                    agree=bool(np.array_equal(mask, ours.face_mask) and len(IF) == ours.num_pairs),
                )
            rows.append(row)
            print(
                f"{name:<10} {row['faces']:>8} {row['faces_hit']:>10} {ms:>9.2f} "
                f"{row.get('libigl_ms', float('nan')):>10.2f} {row.get('agree', '-')}"
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
