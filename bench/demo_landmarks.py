"""Where the demo's landmark error comes from: MediaPipe's detection on the demo character
against its true landmarks (the template's table carried by the shape targets), and a finished
demo run's avatar against the same truth, per landmark group.

    python bench/demo_landmarks.py [--run demo/] [--json out.json]

Errors are in the template's frame (the target placed by the run's recovered alignment, as
``metrics.json``'s ``landmark_error`` is) over the target's head height, averaged over the
table's landmarks the group holds. ``detected``: the fit's target landmarks (the detection's
landmarks that ``hew.fit.detect_target_landmarks`` keeps) against the truth: the floor L_lmk
pulls towards; ``avatar``: the run's fitted landmarks; ``template``: the aligned template's.

    python bench/demo_landmarks.py --variants equal,spread,... [--seeds 0,1,2] [--steps 150]

fits the demo's character once per variant of the target-landmark detection or of L_lmk
and seed (:data:`VARIANTS`; the target's detection made once per detection setting and
cached in ``--cache``, the template's reading made once per variant; ``--landmark W`` sets
L_lmk's weight) and prints what ``hew demo``'s ``metrics.json`` holds
(``hew.fit.fit_metrics``): the landmark error against the true landmarks, chamfer,
self-intersection, silhouette IoU. ``equal``: every kept landmark alike; ``spread``: the
inverse of each landmark's fused variance (``hew.fit.landmark_spread_weights``);
``silhouette``: without the landmarks whose surface turns more than 60 degrees from the face's
front (on the silhouette of the fused views); ``geman-mcclure``: equal, a robust L_lmk of scale
0.1 x the interocular distance; ``front7``: the views at 0 and 20 degrees fused (13 up to 40
otherwise); ``calibrated*``: the targets moved by the detector's error on the template itself
(``hew.fit.calibrated_landmark_targets``); ``calibrated-equal`` is ``fit_mesh``'s default,
``calibrated`` adds ``spread``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pickle
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew import fit  # noqa: E402
from hew.evaluate.drift import landmark_error  # noqa: E402
from hew.run.demo import demo_character  # noqa: E402
from hew.templates import get_template  # noqa: E402


def landmark_groups() -> dict[str, set[int]]:
    """MediaPipe's named landmark groups (face oval, lips, eyes, brows, irises, nose)."""
    from mediapipe.python.solutions import face_mesh_connections as c

    names = {"face oval": "FACEMESH_FACE_OVAL", "lips": "FACEMESH_LIPS",
             "eyes": ("FACEMESH_LEFT_EYE", "FACEMESH_RIGHT_EYE"),
             "brows": ("FACEMESH_LEFT_EYEBROW", "FACEMESH_RIGHT_EYEBROW"),
             "irises": "FACEMESH_IRISES", "nose": "FACEMESH_NOSE"}
    groups = {}
    for group, attrs in names.items():
        ids: set[int] = set()
        for attr in (attrs,) if isinstance(attrs, str) else attrs:
            for edge in getattr(c, attr, ()):
                ids.update(edge)
        groups[group] = ids
    return groups


# variant -> (detect_mesh's spread_degrees, fit_mesh's calibrate_detected and weigh_detected,
# what else changes)
VARIANTS = {
    "equal": ((0.0, 20.0, 40.0), False, False, None),
    "spread": ((0.0, 20.0, 40.0), False, True, None),
    "silhouette": ((0.0, 20.0, 40.0), False, False, "silhouette"),
    "geman-mcclure": ((0.0, 20.0, 40.0), False, False, "geman-mcclure"),
    "front7": ((0.0, 20.0), False, False, None),
    "calibrated-equal": ((0.0, 20.0, 40.0), True, False, None),
    "calibrated": ((0.0, 20.0, 40.0), True, True, None),
    "calibrated-silhouette": ((0.0, 20.0, 40.0), True, True, "silhouette"),
    "calibrated-geman-mcclure": ((0.0, 20.0, 40.0), True, False, "geman-mcclure"),
}


def cached_detection(ch: dict, spread_degrees: tuple, cache: Path):
    """``hew.landmarks.detect_mesh`` on the demo's character, made once per setting."""
    from hew import landmarks as LM

    path = cache / f"demo_detection_{'_'.join(f'{d:g}' for d in spread_degrees)}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    found = LM.detect_mesh(ch["vertices"], ch["faces"], what="target",
                           spread_degrees=spread_degrees)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(found))
    return found


def facing_front(ch: dict, found) -> dict[int, float]:
    """Per detected id, the cosine between the target's surface normal under it and the face's
    front: small on the silhouette of the views around the front."""
    v, f = np.asarray(ch["vertices"]), np.asarray(ch["faces"])
    a, b, c = (v[f[found.faces, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return dict(zip(found.ids.tolist(), np.abs(n @ found.front).tolist(), strict=True))


@contextlib.contextmanager
def variant_patches(name: str, ch: dict, found):
    """For one fit: the target's detection replaced by ``found``, and the variant's change to
    L_lmk's targets or loss."""
    import hew.landmarks as LM
    from hew.fit import loop
    from hew.objectives import regularizers

    saved = {(LM, "detect_mesh"): LM.detect_mesh,
             (loop, "detected_landmark_targets"): loop.detected_landmark_targets,
             (regularizers, "landmark_loss"): regularizers.landmark_loss}
    readings: dict = {}

    def detect(vertices, faces, **kwargs):  # the target's cached; the template's read once
        if kwargs.get("what") == "target":
            return found
        key = kwargs.get("what")
        if key not in readings:
            readings[key] = saved[(LM, "detect_mesh")](vertices, faces, **kwargs)
        return readings[key]

    LM.detect_mesh = detect
    extra = VARIANTS[name][3]
    if extra == "silhouette":
        cosine = facing_front(ch, found)
        keep_targets = loop.detected_landmark_targets

        def targets(template, rows, aligned, *gate):
            rows, aligned = keep_targets(template, rows, aligned, *gate)
            keep = np.array([cosine[int(i)] >= 0.5 for i in template.landmarks.ids[rows]])
            return rows[keep], aligned[keep]

        loop.detected_landmark_targets = targets
    elif extra == "geman-mcclure":
        scale = 0.1 * found.interocular * float(ch["template_frame"].scale)

        def robust(vertices, vertex_ids, weights, reference, landmark_weights=None):
            points = regularizers.landmark_points(vertices, vertex_ids, weights)
            d2 = (points - reference.to(points.dtype)).square().sum(-1)
            return (d2 * scale**2 / (d2 + scale**2)).mean()  # ~ d2 near 0, scale² far off

        regularizers.landmark_loss = robust
    try:
        yield
    finally:
        for (module, attr), value in saved.items():
            setattr(module, attr, value)


def run_variants(names: list[str], steps: int, cache: Path, seeds: list[int],
                 landmark: float | None = None) -> list[dict]:
    """One demo fit per variant and seed (``hew demo``'s config at ``steps``, L_lmk's weight
    ``landmark`` or the default; the seed draws the reference cameras and each step's views)
    and its metrics."""
    from hew.fit.loop import FitConfig, fit_mesh
    from hew.fit.outputs import fit_metrics

    template = get_template("makehuman")
    ch = demo_character(template)
    truth = {"ids": ch["landmarks"]["ids"], "positions": np.asarray(ch["landmarks"]["positions"])}
    rows = []
    for name, seed in [(n, s) for s in seeds for n in names]:
        if name not in VARIANTS:
            raise SystemExit(f"unknown variant {name!r}; one of {', '.join(VARIANTS)}")
        degrees, calibrate, weigh, _ = VARIANTS[name]
        found = cached_detection(ch, degrees, cache)
        load = os.getloadavg()[0]
        with variant_patches(name, ch, found):
            result = fit_mesh(template, ch["vertices"], ch["faces"],
                              FitConfig.from_dict({"steps": steps, "seed": seed,
                                                   "regularizers.landmark": landmark}),
                              progress=False, calibrate_detected=calibrate,
                              weigh_detected=weigh)
        m = fit_metrics(template, result.vertices, target=(ch["vertices"], ch["faces"]),
                        reference=result.reference, true_landmarks=truth,
                        alignment=result.alignment)
        reading = result.alignment_info.get("template_reading") or {}
        row = {"variant": name, "seed": seed, "landmark_weight": landmark,
               "landmark_error": m["landmark_error"]["mean_relative"],
               "chamfer": m["chamfer"]["relative"],
               "self_intersection": m["self_intersection"]["ratio"],
               "silhouette_iou": m["silhouette_iou"], "face_check": m["face_check"].get("error"),
               "fit_seconds": result.seconds, "template_reading_seconds": reading.get("seconds"),
               "load": [load, os.getloadavg()[0]]}
        rows.append(row)
        print(f"{name:24s} seed {seed} landmark {100 * row['landmark_error']:.3f} %  chamfer "
              f"{100 * row['chamfer']:.3f} %  self-int {100 * row['self_intersection']:.2f} %  "
              f"IoU {row['silhouette_iou']:.4f}  fit {row['fit_seconds']:.0f} s  template "
              f"reading {row['template_reading_seconds']} s  load "
              f"{row['load'][0]:.1f}->{row['load'][1]:.1f}", flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="a finished hew demo run folder (avatar.obj, alignment.json)")
    p.add_argument("--json")
    p.add_argument("--variants", help="comma-separated variants to fit (see the module notes)")
    p.add_argument("--steps", type=int, default=150, help="fit steps (hew demo's 150)")
    p.add_argument("--cache", default="/tmp/hew_demo_landmarks",
                   help="folder of the cached target detections")
    p.add_argument("--seeds", default="0", help="comma-separated fit seeds (hew demo's 0)")
    p.add_argument("--landmark", type=float, help="L_lmk's weight (default: the fit's)")
    args = p.parse_args()
    if args.variants:
        rows = run_variants(args.variants.split(","), args.steps, Path(args.cache),
                            [int(x) for x in args.seeds.split(",")], args.landmark)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
    from hew.mesh.io import read_obj

    template = get_template("makehuman")
    ch = demo_character(template)
    truth_ids = np.asarray(ch["landmarks"]["ids"])
    truth = np.asarray(ch["landmarks"]["positions"])
    if args.run:
        a = json.loads((Path(args.run) / "alignment.json").read_text())["target_to_template"]
        alignment = fit.Similarity(a["scale"], a["rotation"], a["translation"])
    else:
        alignment = fit.align_target_mesh(template, ch["vertices"], ch["faces"])[0]
    aligned_target = alignment.apply(ch["vertices"])
    height = float(np.ptp(aligned_target[:, 1]))
    detected, _ = fit.detect_target_landmarks(ch["vertices"], ch["faces"])
    det = dict(zip(detected["ids"].tolist(), alignment.apply(detected["positions"]),
                   strict=True))
    row_of = {int(i): r for r, i in enumerate(template.landmarks.ids.tolist())}
    rows = np.array([row_of[int(i)] for i in truth_ids])
    true_t = alignment.apply(truth)
    def dist(points, truth):  # per landmark, NaN where a detection is missing
        return landmark_error(points, truth, height)["per_landmark"]

    err = {"template": dist(template.landmark_positions()[rows], true_t)}
    if args.run:
        avatar = read_obj(Path(args.run) / "avatar.obj")["vertices"]
        err["avatar"] = dist(template.landmark_positions(avatar)[rows], true_t)
    det_t = np.array([det[int(i)] if int(i) in det else np.full(3, np.nan) for i in truth_ids])
    err["detected"] = dist(det_t, true_t)
    if args.run:  # how closely the fit followed the detection
        err["avatar-det"] = dist(template.landmark_positions(avatar)[rows], det_t)
    groups = landmark_groups()
    grouped = set().union(*groups.values())
    groups["other"] = set(truth_ids.tolist()) - grouped
    report = {}
    cols = list(err)
    print(f"{'group':10s} {'n':>4s} " + " ".join(f"{c:>10s}" for c in cols)
          + "  share of the avatar's sum" * bool(args.run))
    total = {c: np.nansum(err[c]) for c in cols}
    for name, ids in [*groups.items(), ("all", set(truth_ids.tolist()))]:
        sel = np.isin(truth_ids, list(ids))
        if not sel.any():
            continue
        means = {c: float(np.nanmean(err[c][sel]) / height) for c in cols}
        report[name] = {"count": int(sel.sum()), **means}
        # the detection's mean offset from the truth (template axes: x left, y up, z front)
        report[name]["detected_offset"] = (np.nanmean(det_t[sel] - true_t[sel], axis=0)
                                           / height).tolist()
        share = ""
        if args.run:
            share = f"  {100 * np.nansum(err['avatar'][sel]) / total['avatar']:5.1f} %"
        print(f"{name:10s} {int(sel.sum()):4d} "
              + " ".join(f"{100 * means[c]:9.2f}%" for c in cols) + share
              + "  detected offset xyz " + " ".join(
                  f"{100 * x:+.2f}" for x in report[name]["detected_offset"]) + " %")
    if args.run:
        # what the error would be if every landmark of a group sat exactly on the truth
        for name, ids in groups.items():
            sel = np.isin(truth_ids, list(ids))
            if not sel.any():
                continue
            e = err["avatar"].copy()
            e[sel] = 0.0
            report[name]["all_without_it"] = float(e.mean() / height)
    report["head_height"] = height
    report["detected_kept"] = int(len(det))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
