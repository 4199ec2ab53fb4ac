"""Animate a head with ARKit blendshapes: set a few weights over a short sequence, write the
frames (OBJ per frame) and one GLB whose morph targets carry the blendshapes.

    python examples/animate_blendshapes.py                      # the built-in template
    python examples/animate_blendshapes.py --avatar avatar.obj  # an avatar with its topology
    python examples/animate_blendshapes.py --frames 24 --out out/anim

With ``--avatar`` (a mesh with the template's vertex order, e.g. one hew generated) the
blendshapes are first transferred to the avatar's shape by deformation transfer, so a wider
jaw opens wider and a turned head opens its mouth along its own axis.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hew.mesh.io import export_template, write_glb, write_obj
from hew.templates import get_template, transfer_blendshapes

# (blendshape, weight at each key time); keys at 0, 1/3, 2/3, 1 of the sequence
KEYS = {
    "jawOpen": [0.0, 0.6, 0.2, 0.0],
    "mouthSmileLeft": [0.0, 0.3, 0.9, 0.0],
    "mouthSmileRight": [0.0, 0.3, 0.9, 0.0],
    "eyeBlinkLeft": [0.0, 0.0, 1.0, 0.0],
    "eyeBlinkRight": [0.0, 0.0, 1.0, 0.0],
    "browInnerUp": [0.0, 0.8, 0.0, 0.0],
}


def weights_at(t: float) -> dict[str, float]:
    """Blendshape weights at time t in [0, 1], piecewise linear between the keys."""
    times = np.linspace(0.0, 1.0, 4)
    return {name: float(np.interp(t, times, values)) for name, values in KEYS.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--template", default="makehuman", help="template name or file")
    ap.add_argument("--avatar", help="a deformed avatar mesh with the template's topology")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--out", type=Path, default=Path("out/animate_blendshapes"))
    args = ap.parse_args()

    template = get_template(args.template)
    missing = [n for n in KEYS if n not in template.blendshapes]
    if missing:
        raise SystemExit(f"template {template.name!r} lacks blendshapes {missing}")
    head = template
    if args.avatar:
        avatar = get_template(args.avatar)
        if avatar.vertices.shape != template.vertices.shape:
            raise SystemExit("the avatar must have the template's vertices (same count and order)")
        offsets = transfer_blendshapes(template, avatar.vertices, names=list(KEYS))
        head = template.with_vertices(avatar.vertices, name="avatar", blendshapes=offsets)

    args.out.mkdir(parents=True, exist_ok=True)
    for k in range(args.frames):
        w = weights_at(k / max(args.frames - 1, 1))
        frame = head.vertices + sum(w[n] * head.blendshapes[n] for n in KEYS)
        write_obj(head, args.out / f"frame_{k:03d}.obj", vertices=frame)
    # One GLB with the blendshapes as named morph targets (a viewer or engine animates them)
    # and the mid-sequence weights as its default pose.
    only = {n: head.blendshapes[n] for n in KEYS}
    write_glb(head, args.out / "head.glb", blendshapes=only, morph_weights=weights_at(0.5))
    export_template(head, args.out / "rest.obj")  # with landmarks.json and parts.json
    print(f"wrote {args.frames} frames, head.glb and rest.obj to {args.out}")


if __name__ == "__main__":
    main()
