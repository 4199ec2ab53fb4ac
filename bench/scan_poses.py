"""Real head meshes of other topology in random poses, through the product's own path.

    python bench/scan_poses.py /tmp/scans/*.obj --poses 20 --json align.json
    python bench/scan_poses.py /tmp/scans/*.obj --poses 20 --fit 0,1 --json fit.json

For each mesh (``bench/scan_meshes.py`` prepares them) the mesh is first aligned as given (the
reference pose), then in each of ``--poses`` random poses: a rotation (even poses one of the 24
axis-aligned turns, upside down included, odd poses uniform on SO(3)), a scale that makes the
mesh's bounding-box diagonal 0.1 to 500 units (log-uniform: a head in metres, centimetres or
millimetres) and a translation of up to 10 diagonals. Every pose runs ``hew.fit``'s alignment
(``align_target_mesh``: MediaPipe detection on the mesh, then the landmark similarity and ICP,
or moments + ICP where no face is found) with ``hew fit --target``'s defaults; ``--fit`` also
runs the whole ``fit_mesh`` at those pose indices and its ``fit_metrics``.

Per pose: ``face_deg``, the angle between the template's front (+z) mapped into the posed mesh
and the mesh's own front (the detection's at the reference pose, turned by the pose): "face on
the face" is within 10 degrees; ``rot_deg``, ``scale_err`` and ``shift``, the recovered
similarity against the one recovered at the reference pose composed with the pose's inverse
(the rotation angle between them; |scale ratio - 1|; the RMS distance between the mesh's
vertices placed by the two, over the template's head height). Fits add chamfer / head height,
self-intersection, the face check on the result, and the landmark error against the mesh's
landmarks detected at the reference pose (its own, not ground truth) over the head height.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew import fit  # noqa: E402
from hew.templates import get_template  # noqa: E402


def random_poses(count: int, diagonal: float, seed: int) -> list[fit.Similarity]:
    """``count`` random similarities for a mesh of bounding-box diagonal ``diagonal``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    turns = fit._proper_signed_permutations()
    order = rng.permutation(len(turns))
    poses = []
    for i in range(count):
        if i % 2 == 0:
            rot = turns[order[(i // 2) % len(turns)]]
        else:
            rot = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        size = 10 ** rng.uniform(math.log10(0.1), math.log10(500.0))
        scale = size / diagonal
        poses.append(fit.Similarity(scale, rot, rng.normal(size=3) * 10.0 * size / math.sqrt(3)))
    return poses


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between rotations [3, 3]."""
    c = (np.trace(a @ b.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def angle(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def align_once(template, v, f, cfg) -> tuple[fit.Similarity, dict, float]:
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        alignment, info, _, _, _ = fit.align_target_mesh(template, v, f, cfg)
    info["warnings"] = [str(w.message) for w in caught]
    return alignment, info, time.perf_counter() - start


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("meshes", nargs="+")
    p.add_argument("--poses", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fit", default="", help="pose indices to fit in full, e.g. 0,1")
    p.add_argument("--steps", type=int, default=None, help="fit steps (hew fit's 300)")
    p.add_argument("--json", help="write the per-pose rows here (updated after each pose)")
    args = p.parse_args()
    import trimesh

    template = get_template("makehuman")
    head_height = float(np.ptp(template.vertices[:, 1]))
    cfg = fit.FitConfig()
    if args.steps is not None:
        cfg = fit.FitConfig(steps=args.steps)
    fit_at = {int(i) for i in args.fit.split(",") if i.strip()}
    rows = []
    for path in args.meshes:
        name = Path(path).stem
        mesh = trimesh.load(path, process=False, force="mesh")
        v0, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        diagonal = float(np.linalg.norm(np.ptp(v0, axis=0)))
        a0, info0, sec0 = align_once(template, v0, f, cfg)
        det0 = info0.get("landmark_detection", {})
        if not det0.get("found"):
            print(f"{name}: no face found at the reference pose; skipped")
            rows.append({"mesh": name, "pose": "reference", "found": False})
            continue
        front0 = np.asarray(det0["front"])
        # the mesh's own landmarks at the reference pose (the landmark error's reference)
        lm0 = fit.detect_target_landmarks(v0, f)[0] if fit_at else None
        print(f"{name}: reference {info0['method']}, {sec0:.1f} s "
              f"(detection {det0['seconds']:.1f} s, {det0['views_tried']} detector runs)")
        for i, pose in enumerate(random_poses(args.poses, diagonal, args.seed)):
            v = pose.apply(v0)
            a, info, sec = align_once(template, v, f, cfg)
            det = info.get("landmark_detection", {})
            expected = a0.compose(pose.inverse())
            front = pose.apply_directions(front0[None])[0]
            template_front = a.inverse().apply_directions(np.array([[0.0, 0.0, 1.0]]))[0]
            shift = float(np.sqrt(((a.apply(v) - a0.apply(v0)) ** 2).sum(1).mean()))
            row = {"mesh": name, "pose": i, "method": info["method"],
                   "found": bool(det.get("found")),
                   "pose_scale": pose.scale, "face_deg": angle(template_front, front),
                   "rot_deg": rotation_angle(a.rotation, expected.rotation),
                   "scale_err": abs(a.scale / expected.scale - 1.0),
                   "shift": shift / head_height, "seconds": sec,
                   "detect_seconds": det.get("seconds"), "detector_runs": det.get("views_tried"),
                   "landmarks": det.get("landmarks")}
            if i in fit_at:
                start = time.perf_counter()
                result = fit.fit_mesh(template, v, f, cfg, progress=False)
                wall = time.perf_counter() - start
                true = {"ids": lm0["ids"], "positions": pose.apply(lm0["positions"])}
                m = fit.fit_metrics(template, result.vertices, target=(v, f),
                                    reference=result.reference, true_landmarks=true,
                                    alignment=result.alignment)
                fd = result.alignment_info.get("landmark_detection", {})
                row.update({
                    "fit_wall_seconds": wall, "fit_seconds": result.seconds,
                    "fit_detect_seconds": fd.get("seconds"),
                    "chamfer_rel": m["chamfer"]["relative"],
                    "chamfer_template_rel": m["chamfer"]["template_relative"],
                    "self_intersection": m["self_intersection"]["ratio"],
                    "landmark_error_rel": m["landmark_error"]["mean_relative"],
                    "landmark_error_template_rel": m["landmark_error"]["template_mean_relative"],
                    "silhouette_iou": m["silhouette_iou"], "face_check": m.get("face_check"),
                    "fit_face_deg": angle(result.alignment.inverse().apply_directions(
                        np.array([[0.0, 0.0, 1.0]]))[0], front)})
            rows.append(row)
            extra = ""
            if "chamfer_rel" in row:
                fc = row["face_check"] or {}
                extra = (f" | fit chamfer {100 * row['chamfer_rel']:.3f} % lmk "
                         f"{100 * row['landmark_error_rel']:.2f} % SI "
                         f"{100 * row['self_intersection']:.2f} % face check "
                         f"{fc.get('found')} {row['fit_wall_seconds']:.0f} s")
            print(f"{name} pose {i:2d} x{pose.scale:9.3g} {row['method']:14s} face "
                  f"{row['face_deg']:6.1f} deg rot {row['rot_deg']:6.2f} deg scale "
                  f"{row['scale_err']:.4f} shift {row['shift']:.4f} {sec:5.1f} s{extra}",
                  flush=True)
            if args.json:
                Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    done = [r for r in rows if r.get("pose") != "reference"]
    for name in dict.fromkeys(r["mesh"] for r in done):
        rs = [r for r in done if r["mesh"] == name]
        ok = sum(r["face_deg"] <= 10.0 for r in rs)
        print(f"{name}: face on the face {ok}/{len(rs)}, rot median "
              f"{np.median([r['rot_deg'] for r in rs]):.2f} max {max(r['rot_deg'] for r in rs):.2f}"
              f" deg, detection {np.median([r['detect_seconds'] or 0 for r in rs]):.1f} s median")
    return 0


if __name__ == "__main__":
    sys.exit(main())
