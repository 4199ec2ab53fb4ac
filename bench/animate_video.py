"""The closed loop of ``hew animate --video`` and its speed.

The built-in head (makehuman, its ARKit shapes) is rendered animated with known weights (each of
jawOpen, mouthSmileLeft/Right, eyeBlinkLeft/Right, browInnerUp, mouthPucker alone, then random
mixes) and known head turns, textured with its eyes and teeth posed per frame
(``hew.capture.synthetic_clip``; ``--grey`` also the grey, eyeless renders of
``hew.landmarks``), written to an MP4 and captured back (``hew.capture.capture``) twice on the
same clip: with the avatar calibrated at rest and turned (``CALIBRATION_TURNS``, the default)
and from its frontal render only. Reported per run: per shape the correlation and mean
absolute error of the recovered weight against the truth, the other 45 shapes' mean weight
(truth 0), the head angles' errors in degrees, and the time split: the rig (the avatar read,
its landmark rig and its calibration renders detected), detection (reading the video and
MediaPipe's face mesh), solve (pose and weights per frame, smoothing); and the render
(``hew.animate.render_frames`` of the result at the same size, the MP4/GIF side). Then, on
the same textured clip, the solve's variants side by side (``ABLATIONS``: MediaPipe's plain or
refined landmarks, the table's or the surface basis, with or without the neutral's drift with
the yaw, lambda, the pose on the rigid landmarks alone or on every landmark, the angles'
smoothing).

    python bench/animate_video.py                     # 512^2, 30 fps, 180 frames
    python bench/animate_video.py --resolution 256 --hold 0.4 --mixes 1 --out /tmp/av.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from hew import animate as anim
from hew import capture as cap
from hew.mesh.io import export_template
from hew.templates import get_template
from hew.templates.makehuman import ARKIT_BLENDSHAPES

GOALS = {"correlation_min": 0.8, "angle_error_max_degrees": 3.0, "analysis_fps_min": 10.0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--resolution", type=int, default=512)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--hold", type=float, default=0.6, help="seconds per shape and per mix")
    p.add_argument("--mixes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--render-frames", type=int, default=30,
                   help="frames of the result rendered for the render timing")
    p.add_argument("--grey", action="store_true",
                   help="also the grey, eyeless clip of hew.landmarks' renders")
    p.add_argument("--no-ablations", dest="ablations", action="store_false",
                   help="skip the side-by-side variants of the solve on the textured clip")
    p.add_argument("--out", default="bench/results/animate_video_cpu.json")
    args = p.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="hew_bench_video_"))
    template = get_template("makehuman")
    avatar = work / "head.glb"
    export_template(template, avatar)  # with head.landmarks.json beside it
    truth = cap.closed_loop_curves(args.fps, args.hold, args.mixes, args.seed)
    model = anim.load_avatar_glb(avatar)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    result = {
        "schema": "hew.bench.animate_video/2",
        "date": datetime.date.today().isoformat(), "commit": commit,
        "device": f"{os.cpu_count()}-core CPU", "config": vars(args), "goals": GOALS, "runs": {}}
    clips = ("textured", "grey") if args.grey else ("textured",)
    for look in clips:
        start = time.perf_counter()
        clip = cap.write_clip(cap.synthetic_clip(template, truth, args.resolution,
                                                 grey=look == "grey"),
                              work / f"clip_{look}.mp4", args.fps)
        clip_seconds = time.perf_counter() - start
        for calibration, turns in (("turns", cap.CALIBRATION_TURNS),
                                   ("frontal", ((0.0, 0.0, 0.0),))):
            timings: dict = {}
            got = cap.capture(avatar, clip, fov=30.0, timings=timings,
                              calibration_turns=turns)
            run = _scores(got, truth, timings)
            run["seconds"]["synthetic_clip"] = round(clip_seconds, 2)
            result["runs"][f"{look}_clip/{calibration}_calibration"] = run
            if look == "textured" and calibration == "turns":
                kept = got
        if look == "textured" and args.ablations:
            result["ablations"] = _ablations(model, avatar, clip, truth, args.resolution)
    result["load_average"] = [round(x, 2) for x in os.getloadavg()]

    part = anim.Curves(kept.weights[:args.render_frames], kept.times[:args.render_frames],
                       kept.fps, kept.head[:args.render_frames])
    start = time.perf_counter()
    rendered = sum(1 for _ in anim.render_frames(model, part, args.resolution))
    render_seconds = time.perf_counter() - start
    result["render"] = {"seconds_per_frame": round(render_seconds / max(rendered, 1), 4),
                        "fps": round(rendered / render_seconds, 1)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


# The side-by-side variants (``_ablations``), each what it changes from the default: MediaPipe's
# refined landmarks, the surface basis, the neutral's drift with the yaw, lambda, the pose's
# weight of the non-rigid landmarks (``FaceRig.pose_others``), the angles' smoothing window
# (``smooth_solved``'s; 0.15: as the weights').
DEFAULT = {"refine": True, "surface": True, "drift": True, "regularizer": cap.REGULARIZER,
           "pose_others": cap.POSE_OTHERS, "head_smooth": cap.HEAD_SMOOTH_SECONDS}
ABLATIONS = {
    "plain landmarks, table basis, no drift": {"refine": False, "surface": False,
                                               "drift": False},
    "plain landmarks": {"refine": False},
    "table basis, no drift": {"surface": False, "drift": False},
    "no drift": {"drift": False},
    "lambda 3e-4": {"regularizer": 3e-4},
    "rigid landmarks only in the pose": {"pose_others": 0.0},
    "rigid landmarks only, angles smoothed as the weights": {"pose_others": 0.0,
                                                             "head_smooth": 0.15},
    "pose on every landmark, weight 0.2": {"pose_others": 0.2},
    "pose on every landmark, weight 1": {"pose_others": 1.0},
    "angles smoothed as the weights": {"head_smooth": 0.15},
    "default": {},
}


def _ablations(model, avatar: Path, clip: Path, truth: anim.Curves, resolution: int) -> dict:
    """Per variant of ``ABLATIONS``, on the same clip: the correlations and angle errors of the
    solve (``hew.capture.solve_frame``, smoothed as ``capture`` does) from the clip's landmarks
    and the avatar's calibration renders, each tracked with and without MediaPipe's refinement
    once."""
    renders = list(cap.front_renders(model, np.zeros((len(cap.CALIBRATION_TURNS), 52)),
                                     np.asarray(cap.CALIBRATION_TURNS), resolution))
    frames = list(cap.read_video(clip)[0])
    focal = cap.focal_pixels(30.0, frames[0].shape[0])
    tracked = {}
    for refine in (False, True):
        views = []
        for image in renders:
            tracker = cap.VideoTracker(refine=refine, settle=4)
            views.append(tracker(image))
            tracker.close()
        tracker = cap.VideoTracker(refine=refine)
        tracked[refine] = (views, [tracker(f) for f in frames])
        tracker.close()
    table = cap.avatar_landmark_weights(avatar, len(model.vertices))
    out = {}
    for name, change in ABLATIONS.items():
        v = {**DEFAULT, **change}
        views, points = tracked[v["refine"]]
        rig = cap.face_rig(model, *table, calibrate=False)
        rig.pose_others = v["pose_others"]
        cap._calibrate_views(rig, views, cap.CALIBRATION_TURNS, resolution,
                             model if v["surface"] else None)
        if not v["drift"]:  # and the angles' gain measured without it, as the frames read
            rig.turn_drift = None
            cap._angle_gain(rig, views, np.asarray(cap.CALIBRATION_TURNS),
                            cap.focal_pixels(cap.DETECTION_FOV, resolution))
        solved = np.array([np.concatenate(cap.solve_frame(rig, p, regularizer=v["regularizer"],
                                                          focal=focal)) for p in points])
        solved = cap.smooth_solved(solved, truth.fps, 0.15, head_seconds=v["head_smooth"])
        weights = np.zeros((len(points), len(ARKIT_BLENDSHAPES)))
        weights[:, [ARKIT_BLENDSHAPES.index(n) for n in rig.names]] = np.clip(solved[:, :-3],
                                                                              0, 1)
        corr = {n: round(float(np.corrcoef(weights[:, ARKIT_BLENDSHAPES.index(n)],
                                           truth.weights[:, ARKIT_BLENDSHAPES.index(n)])[0, 1]),
                         3) for n in cap.CLOSED_LOOP_SHAPES}
        error = np.degrees(np.abs(solved[:, -3:] - truth.head))
        out[name] = {"correlation": corr, **{f"angle_error_{k}_degrees": dict(zip(
            ("yaw", "pitch", "roll"), np.round(e, 2).tolist(), strict=True))
            for k, e in (("max", error.max(0)), ("mean", error.mean(0)))}}
    return out


def _scores(got: anim.Curves, truth: anim.Curves, timings: dict) -> dict:
    """Per shape correlation and mean error, the other shapes' mean weight, the head angles'
    errors (degrees), the times and frames a second, the goals met, of one capture."""
    shapes = {}
    for name in cap.CLOSED_LOOP_SHAPES:
        k = ARKIT_BLENDSHAPES.index(name)
        corr = float(np.corrcoef(got.weights[:, k], truth.weights[:, k])[0, 1])
        shapes[name] = {"correlation": round(corr, 3),
                        "mean_abs_error": round(float(np.abs(got.weights[:, k]
                                                             - truth.weights[:, k]).mean()), 3),
                        "meets_correlation": bool(corr >= GOALS["correlation_min"])}
    others = [k for k, n in enumerate(ARKIT_BLENDSHAPES) if n not in cap.CLOSED_LOOP_SHAPES]
    error = np.degrees(np.abs(got.head - truth.head))
    angles = {n: {"max": round(float(error[:, k].max()), 2),
                  "mean": round(float(error[:, k].mean()), 2)}
              for k, n in enumerate(("yaw", "pitch", "roll"))}
    frames = timings["frames"]
    analysis = timings["detect_seconds"] + timings["solve_seconds"]
    fps = {"detect": round(frames / timings["detect_seconds"], 1),
           "solve": round(frames / timings["solve_seconds"], 1),
           "analysis": round(frames / analysis, 1)}
    return {
        "frames": frames, "faces_found": timings["faces_found"], "shapes": shapes,
        "other_shapes_mean_weight": round(float(got.weights[:, others].mean()), 4),
        "head_angle_error_degrees": angles,
        "seconds": {"rig": round(timings["rig_seconds"], 2),
                    "detect": round(timings["detect_seconds"], 2),
                    "solve": round(timings["solve_seconds"], 2)},
        "fps": fps,
        "goals_met": {
            "correlation": [n for n, s in shapes.items() if s["meets_correlation"]],
            "angles": all(a["max"] <= GOALS["angle_error_max_degrees"] for a in angles.values()),
            "analysis_fps": fps["analysis"] >= GOALS["analysis_fps_min"]}}


if __name__ == "__main__":
    raise SystemExit(main())
