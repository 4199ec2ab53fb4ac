"""Animate an avatar from ARKit curves: keyed weights and head turns -> curves -> a GLB with a
glTF animation, an MP4, a GIF and weights.csv (what ``hew animate`` writes).

    python examples/animate_from_curves.py                          # the built-in head
    python examples/animate_from_curves.py --avatar demo/           # a hew fit / demo run
    python examples/animate_from_curves.py --curves take.csv        # your Live Link Face take

The same from the shell: ``hew animate demo/ --curves take.csv --out demo_anim``. A capture
source of your own (a tracker, a video) only has to produce a ``hew.animate.Curves``: weights
[T, 52] in ``ARKIT_BLENDSHAPES`` order, times, fps and optional head yaw / pitch / roll.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hew.animate import Curves, animate, read_curves, write_weights_csv
from hew.mesh.io import write_glb
from hew.templates import get_template
from hew.templates.makehuman import ARKIT_BLENDSHAPES

# (shape, weight at each key); keys evenly spread over the clip, linear in between
KEYS = {
    "jawOpen": [0.0, 0.7, 0.1, 0.0, 0.0],
    "mouthSmileLeft": [0.0, 0.0, 0.8, 0.3, 0.0],
    "mouthSmileRight": [0.0, 0.0, 0.8, 0.3, 0.0],
    "eyeBlinkLeft": [0.0, 0.0, 0.0, 1.0, 0.0],
    "eyeBlinkRight": [0.0, 0.0, 0.0, 1.0, 0.0],
    "browInnerUp": [0.0, 0.9, 0.2, 0.0, 0.0],
}
HEAD_KEYS = {"headYaw": [0.0, 0.3, 0.0, -0.3, 0.0], "headPitch": [0.0, 0.0, 0.15, 0.0, 0.0]}


def keyed_curves(seconds: float, fps: float) -> Curves:
    """Curves sampled at ``fps`` from KEYS and HEAD_KEYS (radians)."""
    times = np.arange(int(round(seconds * fps)) + 1) / fps
    keys = np.linspace(0.0, times[-1], 5)
    weights = np.zeros((len(times), len(ARKIT_BLENDSHAPES)))
    for name, values in KEYS.items():
        weights[:, ARKIT_BLENDSHAPES.index(name)] = np.interp(times, keys, values)
    head = np.zeros((len(times), 3))
    for k, name in enumerate(("headYaw", "headPitch", "headRoll")):
        head[:, k] = np.interp(times, keys, HEAD_KEYS.get(name, [0.0] * 5))
    return Curves(weights, times, fps, head, source="keyed")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--avatar", help="a hew run folder or a GLB hew wrote (default: the "
                    "built-in head, exported to OUT/head.glb)")
    ap.add_argument("--curves", help="a curves file (Live Link Face CSV, plain CSV, JSON); "
                    "default: the keyed curves above, written to OUT/keyed.csv")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--fps", type=float, default=24.0)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--out", type=Path, default=Path("out/animate_from_curves"))
    args = ap.parse_args(argv)

    args.out.mkdir(parents=True, exist_ok=True)
    avatar = args.avatar
    if avatar is None:
        avatar = write_glb(get_template("makehuman"), args.out / "head.glb")
    if args.curves:
        curves = read_curves(args.curves)
    else:
        # written and read back, as a file from elsewhere would be
        curves = read_curves(write_weights_csv(keyed_curves(args.seconds, args.fps),
                                               args.out / "keyed.csv"))
    for warning in curves.warnings:
        print(f"warning: {warning}")
    metrics = animate(avatar, curves, args.out / "animation", resolution=args.resolution,
                      force=True, progress=True)
    print(f"{metrics['frames']} frames at {metrics['fps']:g} fps: wrote "
          f"{', '.join(metrics['files'])} to {args.out / 'animation'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
