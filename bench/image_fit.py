"""Image targets of real heads: render a scan at N views (shaded images lit from the camera,
masks, normals) placed at a random rotation, translation and scale in centimetres, write them
in the documented format without up/front, fit them with the product's own image fit
(``hew.fit.fit_images``, what ``hew fit --target-images`` runs), and compare with the same scan
fitted as a mesh (``hew.fit.fit_mesh``, ``hew fit --target``).

    python bench/image_fit.py /tmp/si/scans/igea.obj ... --poses 3 --steps 300 --json out.json

Per scan: one mesh fit, whose alignment (scan -> template frame, by the scan's detected
landmarks) is the reference placement: the cameras orbit the scan upright in that frame, as a
photographer holds the camera, and the whole rig is then moved to a random world frame. Per
pose: the face check on the result (face on the face), the pose error of the recovered
placement against that reference (degrees), chamfer / head height against the scan, and the
ratio to the mesh fit's chamfer (goal: at most 1.5).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew import fit  # noqa: E402
from hew.fit.synthetic_target import write_image_target  # noqa: E402
from hew.landmarks import face_check_or_reason  # noqa: E402
from hew.templates import get_template  # noqa: E402


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def _load(path: str) -> tuple[np.ndarray, np.ndarray]:
    from hew.evaluate.report import _load_eval_mesh

    m = _load_eval_mesh(path)
    return np.asarray(m["vertices"], np.float64), np.asarray(m["faces"], np.int64)


def _chamfer(template, vertices, target, alignment) -> float:
    """Symmetric chamfer over the target's head height, the target mapped into the template's
    frame by ``alignment`` (as metrics.json's ``chamfer.relative``)."""
    from hew import objectives as L

    tv = alignment.apply(target[0])
    c = L.chamfer_distance(vertices, template.faces, tv, target[1], samples=20000)
    return float(c["chamfer"]) / float(np.ptp(tv[:, 1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scans", nargs="+")
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--image-size", type=int, default=384, help="rendered image size")
    ap.add_argument("--steps", type=int, default=300, help="fit steps (both fits)")
    ap.add_argument("--align-steps", type=int, default=150)
    ap.add_argument("--resolution", type=int, default=128, help="fit render size")
    ap.add_argument("--landmark-2d", type=float, nargs="+", default=[None],
                    help="2D landmark weights to compare (default: the product's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--keep", help="keep the rendered targets under this folder")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    template = get_template("makehuman")
    rng = np.random.default_rng(args.seed)
    rows = []
    for scan in args.scans:
        v, f = _load(scan)
        cfg = fit.FitConfig(steps=args.steps, resolution=args.resolution, seed=args.seed)
        t0 = time.perf_counter()
        mesh = fit.fit_mesh(template, v, f, cfg, progress=False)
        mesh_s = time.perf_counter() - t0
        mesh_chamfer = _chamfer(template, mesh.vertices, (v, f), mesh.alignment)
        mesh_face = face_check_or_reason(template, mesh.vertices)
        aligned = mesh.alignment.apply(v)  # the scan upright, face along +z, in metres
        print(f"{Path(scan).name}: mesh fit chamfer/height {100 * mesh_chamfer:.3f} %, face "
              f"{mesh_face.get('face_found')}, {mesh_s:.0f} s", flush=True)
        for pose in range(args.poses):
            to_world = fit.Similarity(100.0 * rng.uniform(0.7, 1.4), _random_rotation(rng),
                                      rng.normal(size=3) * 50.0)  # centimetres
            cams = fit.head_cameras(aligned, args.views, int(rng.integers(1 << 16)),
                                    (-15.0, 30.0))
            folder = Path(tempfile.mkdtemp(prefix="hew_image_fit_"))
            write_image_target(folder, aligned, f, cams, args.image_size, to_world=to_world)
            truth = to_world.inverse()  # world -> the reference (mesh-fit) frame
            world = (to_world.apply(aligned), f)
            for weight in args.landmark_2d:
                extra = {} if weight is None else {"regularizers.landmark_2d": weight}
                icfg = fit.FitConfig.from_dict({"steps": args.steps,
                                                "resolution": args.resolution,
                                                "seed": args.seed, **extra})
                t0 = time.perf_counter()
                res = fit.fit_images(template, folder, icfg, progress=False,
                                     align_steps=args.align_steps)
                secs = time.perf_counter() - t0
                chamfer = _chamfer(template, res.vertices, world, res.alignment)
                face = face_check_or_reason(template, res.vertices)
                rep = res.metrics.get("landmark_reprojection", {})
                row = {
                    "scan": Path(scan).name, "pose": pose,
                    "landmark_2d": icfg.regularizers.landmark_2d,
                    "method": res.alignment_info.get("method"),
                    "views_with_face": res.alignment_info.get("landmarks", {}).get(
                        "views_with_face"),
                    "face_found": face.get("face_found"), "face_error": face.get("error"),
                    "pose_error_deg": _angle(res.alignment.rotation, truth.rotation),
                    "scale_ratio": res.alignment.scale / truth.scale,
                    "chamfer_relative": chamfer, "mesh_chamfer_relative": mesh_chamfer,
                    "ratio_to_mesh": chamfer / mesh_chamfer,
                    "reprojection_median": rep.get("error_median"),
                    "reprojection_px": rep.get("error_px_median"),
                    "template_reprojection_median": rep.get("template_error_median"),
                    "silhouette_iou": fit.outputs._silhouette_iou(template, res.vertices,
                                                          res.reference),
                    "seconds": secs, "mesh_seconds": mesh_s,
                    "mesh_face_found": mesh_face.get("face_found"),
                }
                rows.append(row)
                print(json.dumps({k: (round(x, 4) if isinstance(x, float) else x)
                                  for k, x in row.items()}), flush=True)
            if args.keep:
                dest = Path(args.keep) / f"{Path(scan).stem}_{pose}"
                shutil.rmtree(dest, ignore_errors=True)
                shutil.move(str(folder), dest)
            else:
                shutil.rmtree(folder)
    print("\n| scan | pose | w_2d | face on the face | pose error | chamfer / height | mesh fit "
          "| ratio | reprojection / interocular |")
    print("| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        rp = r["reprojection_median"]
        print(f"| {r['scan']} | {r['pose']} | {r['landmark_2d']:g} | "
              f"{'yes' if r['face_found'] else 'no'} | {r['pose_error_deg']:.1f}° | "
              f"{100 * r['chamfer_relative']:.3f} % | {100 * r['mesh_chamfer_relative']:.3f} % | "
              f"{r['ratio_to_mesh']:.2f} | {'n/a' if rp is None else f'{100 * rp:.1f} %'} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
