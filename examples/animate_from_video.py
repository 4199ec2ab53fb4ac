"""Animate an avatar from a video of a face: MediaPipe's face mesh per frame -> the head's pose
and the 52 ARKit weights, fitted against the avatar's own blendshapes -> a GLB with a glTF
animation, an MP4 and a GIF (the source beside the render) and weights.csv (what
``hew animate --video`` writes).

    python examples/animate_from_video.py                           # offline: a synthetic clip
    python examples/animate_from_video.py --video take.mp4          # your take, built-in head
    python examples/animate_from_video.py --video take.mp4 --avatar demo/ --neutral-frame 0

Without ``--video`` it makes the clip itself: the built-in head rendered with known weights
and head turns (``hew.capture.closed_loop_curves``), so it runs offline, and it prints how
close the capture came to the truth. The same from the shell:

    hew template makehuman --out head.glb        # head.glb and head.landmarks.json
    hew animate head.glb --video take.mp4 --side-by-side --out take_anim

The avatar needs its landmark table: a run folder's ``landmarks.json``, or the
``<stem>.landmarks.json`` that ``hew template --out`` writes beside a GLB. For a person's face
(not the avatar's renders) pass ``--neutral-frame K``, a frame where the face rests, and the
camera's vertical field of view (``--fov``, 40 degrees by default, a webcam's). A take lit from
the front, the face filling a fair part of the frame, works best. ``weights.csv`` reads back
with ``hew animate AVATAR --curves weights.csv``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hew.animate import animate
from hew.capture import capture, closed_loop_curves, read_video, synthetic_clip, write_clip
from hew.mesh.io import export_template
from hew.templates import get_template
from hew.templates.makehuman import ARKIT_BLENDSHAPES


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--video", help="a video of a face or a folder of its frames (default: a "
                    "synthetic clip of the built-in head, written to OUT/clip.mp4)")
    ap.add_argument("--avatar", help="a hew run folder or a GLB hew wrote with its "
                    "<stem>.landmarks.json (default: the built-in head, OUT/head.glb)")
    ap.add_argument("--fps", type=float, help="frame rate (a folder of frames needs it)")
    ap.add_argument("--fov", type=float, default=40.0, help="the camera's vertical field of "
                    "view, degrees (the synthetic clip's is 30)")
    ap.add_argument("--neutral-frame", type=int, help="a frame where the face rests")
    ap.add_argument("--resolution", type=int, default=256, help="render size")
    ap.add_argument("--out", type=Path, default=Path("out/animate_from_video"))
    args = ap.parse_args(argv)

    args.out.mkdir(parents=True, exist_ok=True)
    avatar = args.avatar
    if avatar is None:
        avatar = args.out / "head.glb"
        export_template(get_template("makehuman"), avatar)  # and head.landmarks.json
    video, truth, fov = args.video, None, args.fov
    if video is None:
        truth = closed_loop_curves(fps=24.0, hold=0.6, mixes=2)
        video = write_clip(synthetic_clip(get_template("makehuman"), truth, 384),
                           args.out / "clip.mp4", truth.fps)
        fov = 30.0  # the synthetic clip's camera
        print(f"wrote a synthetic clip of {len(truth.times)} frames to {video}")

    timings: dict = {}
    curves = capture(avatar, video, args.fps, fov=fov, neutral_frame=args.neutral_frame,
                     progress=True, timings=timings)
    for warning in curves.warnings:
        print(f"warning: {warning}")
    analysis = timings["detect_seconds"] + timings["solve_seconds"]
    print(f"captured {timings['faces_found']} of {timings['frames']} frames at "
          f"{timings['frames'] / analysis:.1f} frames a second")
    if truth is not None:
        for name in ("jawOpen", "mouthSmileLeft", "browInnerUp", "eyeBlinkLeft"):
            k = ARKIT_BLENDSHAPES.index(name)
            r = np.corrcoef(curves.weights[:, k], truth.weights[:, k])[0, 1]
            print(f"  {name}: correlation with the truth {r:.2f}")
        error = np.degrees(np.abs(curves.head - truth.head)).mean(0)
        print(f"  head yaw / pitch / roll mean error {error.round(1).tolist()} degrees")

    frames = read_video(video, curves.fps)[0]  # again, to show beside the renders
    metrics = animate(avatar, curves, args.out / "animation", resolution=args.resolution,
                      force=True, progress=True, beside=frames)
    print(f"wrote {', '.join(metrics['files'])} to {args.out / 'animation'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
