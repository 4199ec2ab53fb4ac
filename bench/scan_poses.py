"""Real head meshes of other topology in random poses, through the product's own path.

    python bench/scan_poses.py /tmp/scans/*.obj --poses 20 --json align.json
    python bench/scan_poses.py /tmp/scans/*.obj --poses 20 --fit 0,1 --json fit.json [--avatars DIR]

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
    turns = fit.align._proper_signed_permutations()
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


def align_once(template, v, f, cfg) -> tuple[fit.Similarity, dict, float, dict | None]:
    """The alignment, its info, its seconds and the landmarks it used ({"ids", "positions"})."""
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        alignment, info, rows, positions, _ = fit.align_target_mesh(template, v, f, cfg)
    info["warnings"] = [str(w.message) for w in caught]
    used = None
    if rows is not None:
        used = {"ids": template.landmarks.ids[rows], "positions": positions}
    return alignment, info, time.perf_counter() - start, used


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("meshes", nargs="+")
    p.add_argument("--poses", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fit", default="", help="pose indices to fit in full, e.g. 0,1")
    p.add_argument("--fit-only", action="store_true", help="skip the poses not fitted")
    p.add_argument("--only", default="", help="run only these pose indices, e.g. 6,11")
    p.add_argument("--steps", type=int, default=None, help="fit steps (hew fit's 300)")
    p.add_argument("--json", help="write the per-pose rows here (updated after each pose)")
    p.add_argument("--table", action="store_true", help="print --json's table and stop")
    p.add_argument("--avatars", help="write each fitted avatar's vertices here "
                   "(MESH_poseI.npy, template order), to check them again later")
    args = p.parse_args()
    if args.table:
        print_table(json.loads(Path(args.json).read_text()))
        return 0
    import trimesh

    template = get_template("makehuman")
    head_height = float(np.ptp(template.vertices[:, 1]))
    cfg = fit.FitConfig()
    if args.steps is not None:
        cfg = fit.FitConfig(steps=args.steps)
    fit_at = {int(i) for i in args.fit.split(",") if i.strip()}
    only = {int(i) for i in args.only.split(",") if i.strip()}
    rows = []
    if args.json and Path(args.json).is_file():  # resume: keep the rows already measured
        rows = json.loads(Path(args.json).read_text())
    done = {(r["mesh"], r["pose"]) for r in rows}
    meshes = {}
    for path in args.meshes:
        name = Path(path).stem
        mesh = trimesh.load(path, process=False, force="mesh")
        v0, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        ref = next((r for r in rows if r["mesh"] == name and r["pose"] == "reference"), None)
        if ref is None:
            a0, info0, sec0, lm0 = align_once(template, v0, f, cfg)
            det0 = info0.get("landmark_detection", {})
            ref = {"mesh": name, "pose": "reference", "found": bool(det0.get("found")),
                   "method": info0["method"], "seconds": sec0,
                   "detect_seconds": det0.get("seconds"),
                   "detector_runs": det0.get("views_tried"), "front": det0.get("front"),
                   "alignment": a0.to_json(),
                   "landmarks": None if lm0 is None else {
                       "ids": lm0["ids"].tolist(), "positions": lm0["positions"].tolist()}}
            rows.append(ref)
            print(f"{name}: reference {info0['method']}, {sec0:.1f} s (detection "
                  f"{det0.get('seconds')} s, {det0.get('views_tried')} detector runs)",
                  flush=True)
        if not ref["found"]:
            print(f"{name}: no face found at the reference pose; skipped")
            continue
        a = ref["alignment"]
        meshes[name] = (v0, f, fit.Similarity(a["scale"], a["rotation"], a["translation"]),
                        np.asarray(ref["front"]), ref["landmarks"],
                        random_poses(args.poses, float(np.linalg.norm(np.ptp(v0, axis=0))),
                                     args.seed))
    # pose by pose over the meshes, so that a run cut short covers every mesh alike
    for i in range(args.poses):
        for name, (v0, f, a0, front0, lm0, poses) in meshes.items():
            pose = poses[i]
            if (name, i) in done or (args.fit_only and i not in fit_at) or (only and i not in only):
                continue
            v = pose.apply(v0)
            a, info, sec, _ = align_once(template, v, f, cfg)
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
                   "landmarks": det.get("landmarks"), "no_face_reason": det.get("reason"),
                   "surface_refine": {k: info["surface_refine"].get(k) for k in (
                       "accepted", "why", "turn_deg", "landmark_residual", "asymmetry")}
                   if "surface_refine" in info else None}
            if i in fit_at:
                start = time.perf_counter()
                result = fit.fit_mesh(template, v, f, cfg, progress=False)
                wall = time.perf_counter() - start
                if args.avatars:
                    Path(args.avatars).mkdir(parents=True, exist_ok=True)
                    np.save(Path(args.avatars) / f"{name}_pose{i}.npy", result.vertices)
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
                         f"{fc.get('face_found')} {row['fit_wall_seconds']:.0f} s")
            print(f"{name} pose {i:2d} x{pose.scale:9.3g} {row['method']:14s} face "
                  f"{row['face_deg']:6.1f} deg rot {row['rot_deg']:6.2f} deg scale "
                  f"{row['scale_err']:.4f} shift {row['shift']:.4f} {sec:5.1f} s{extra}",
                  flush=True)
            if args.json:
                Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    print_table(rows)
    return 0


def face_check_text(check: dict) -> str:
    if not check.get("face_found"):
        return "not found"
    return f"found, {100 * check['error']:.1f} % of the interocular distance"


def print_table(rows: list[dict]) -> None:
    """The per-mesh summary as a Markdown table. "face on the face": the face found and the
    recovered similarity within 10 degrees of the reference pose's (whose own face_deg, the
    template's front against the detected face's, is given apart)."""
    ref = {r["mesh"]: r for r in rows if r.get("pose") == "reference"}
    done = [r for r in rows if r.get("pose") != "reference"]
    print("| mesh | poses | face found | face on the face | rotation error median / max | "
          "scale error max | shift / head height max | reference face_deg | detection s median |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in dict.fromkeys(r["mesh"] for r in done):
        rs = [r for r in done if r["mesh"] == name]
        rot = [r["rot_deg"] for r in rs]
        ok = sum(r["found"] and r["rot_deg"] <= 10.0 for r in rs)
        print(f"| {name} | {len(rs)} | {sum(r['found'] for r in rs)} | {ok} | "
              f"{np.median(rot):.2f}° / {max(rot):.2f}° | {max(r['scale_err'] for r in rs):.4f} | "
              f"{max(r['shift'] for r in rs):.4f} | "
              f"{min(r['face_deg'] for r in rs):.1f}-{max(r['face_deg'] for r in rs):.1f}° | "
              f"{np.median([r['detect_seconds'] or 0 for r in rs]):.1f} "
              f"(reference {ref.get(name, {}).get('detect_seconds')}) |")
    fits = [r for r in done if "chamfer_rel" in r]
    if fits:
        print("\n| mesh | pose | chamfer / head height (template) | landmark error (template) | "
              "self-intersection | silhouette IoU | face check | fit wall s (detection s) |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | --- | ---: |")
        for r in fits:
            fc = r.get("face_check") or {}
            print(f"| {r['mesh']} | {r['pose']} | {100 * r['chamfer_rel']:.3f} % "
                  f"({100 * r['chamfer_template_rel']:.3f} %) | "
                  f"{100 * r['landmark_error_rel']:.2f} % "
                  f"({100 * r['landmark_error_template_rel']:.2f} %) | "
                  f"{100 * r['self_intersection']:.2f} % | {r['silhouette_iou']:.3f} | "
                  f"{face_check_text(fc)} | {r['fit_wall_seconds']:.0f} "
                  f"({r['fit_detect_seconds']}) |")


if __name__ == "__main__":
    sys.exit(main())
