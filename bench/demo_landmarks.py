"""Where the demo's landmark error comes from: MediaPipe's detection on the demo character
against its true landmarks (the template's table carried by the shape targets), and a finished
demo run's avatar against the same truth, per landmark group.

    python bench/demo_landmarks.py [--run demo/] [--json out.json]

Errors are in the template's frame (the target placed by the run's recovered alignment, as
``metrics.json``'s ``landmark_error`` is) over the target's head height, averaged over the
table's landmarks the group holds. ``detected``: the fit's target landmarks (the detection's
landmarks that ``hew.fit.detect_target_landmarks`` keeps) against the truth: the floor L_lmk
pulls towards; ``avatar``: the run's fitted landmarks; ``template``: the aligned template's.
"""

from __future__ import annotations

import argparse
import json
import os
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="a finished hew demo run folder (avatar.obj, alignment.json)")
    p.add_argument("--json")
    args = p.parse_args()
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
