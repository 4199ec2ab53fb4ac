"""A quick look at a template without the GPU renderer: an orthographic front view (numpy
z-buffer, Lambert shading or part colours) with the ControlNet MediaPipe contours and the
pupils drawn from the template's landmarks, written as PNG.

Run: ``python tools/render_template_preview.py [TEMPLATE] --out preview.png [--parts]
[--blendshape NAME=WEIGHT ...]``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

CONTOURS = (
    Path(__file__).resolve().parent.parent.parent
    / "shared"
    / "reference"
    / "mediapipe_face_contours.json"
)
COLOURS = {
    "face_oval": (10, 200, 10), "lips": (10, 180, 10), "left_eye": (10, 200, 180),
    "left_eyebrow": (10, 220, 180), "right_eye": (180, 200, 10), "right_eyebrow": (180, 220, 10),
}  # fmt: skip
PUPILS = {468: (250, 200, 10), 473: (10, 200, 250)}


def rasterize(
    v2: np.ndarray, z: np.ndarray, faces: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Face id per pixel [H,W] (-1 background) by a z-buffer (larger z is nearer)."""
    depth = np.full((size, size), -np.inf)
    fid = np.full((size, size), -1, dtype=np.int64)
    for k, (i, j, m) in enumerate(faces):
        p = v2[[i, j, m]]
        lo = np.maximum(np.floor(p.min(0)).astype(int), 0)
        hi = np.minimum(np.ceil(p.max(0)).astype(int), size - 1)
        if np.any(hi < lo):
            continue
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1) + 0.5, np.arange(lo[1], hi[1] + 1) + 0.5)
        d = (p[1, 1] - p[2, 1]) * (p[0, 0] - p[2, 0]) + (p[2, 0] - p[1, 0]) * (p[0, 1] - p[2, 1])
        if abs(d) < 1e-12:
            continue
        l1 = ((p[1, 1] - p[2, 1]) * (xs - p[2, 0]) + (p[2, 0] - p[1, 0]) * (ys - p[2, 1])) / d
        l2 = ((p[2, 1] - p[0, 1]) * (xs - p[2, 0]) + (p[0, 0] - p[2, 0]) * (ys - p[2, 1])) / d
        l3 = 1 - l1 - l2
        inside = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
        zz = l1 * z[i] + l2 * z[j] + l3 * z[m]
        sub_d = depth[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
        sub_f = fid[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
        closer = inside & (zz > sub_d)
        sub_d[closer] = zz[closer]
        sub_f[closer] = k
    return fid, depth


def draw_line(img: np.ndarray, a: np.ndarray, b: np.ndarray, colour, width: int = 2) -> None:
    n = int(np.ceil(np.abs(b - a).max())) + 1
    for t in np.linspace(0, 1, n):
        x, y = np.round(a + t * (b - a)).astype(int)
        img[
            max(y - width // 2, 0) : y + (width + 1) // 2,
            max(x - width // 2, 0) : x + (width + 1) // 2,
        ] = colour


def main() -> None:
    from hew.mesh.io import write_image
    from hew.templates import get_template

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("template", nargs="?", default="makehuman")
    ap.add_argument("--out", type=Path, default=Path("preview.png"))
    ap.add_argument("--size", type=int, default=768)
    ap.add_argument("--parts", action="store_true", help="colour faces by part")
    ap.add_argument("--no-landmarks", action="store_true")
    ap.add_argument("--blendshape", action="append", default=[], help="NAME=WEIGHT")
    args = ap.parse_args()

    t = get_template(args.template)
    v = t.vertices.copy()
    for item in args.blendshape:
        name, w = item.split("=")
        v += float(w) * t.blendshapes[name]
    lo, hi = v.min(0), v.max(0)
    centre, half = (lo + hi) / 2, (hi - lo)[:2].max() / 2 * 1.05
    s = args.size
    v2 = np.stack(
        [
            (v[:, 0] - centre[0]) / half * s / 2 + s / 2,
            s / 2 - (v[:, 1] - centre[1]) / half * s / 2,
        ],
        1,
    )
    fid, _ = rasterize(v2, v[:, 2], t.faces, s)
    n = np.cross(v[t.faces[:, 1]] - v[t.faces[:, 0]], v[t.faces[:, 2]] - v[t.faces[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    shade = np.clip(n @ np.array([0.3, 0.4, 0.86]), 0.05, 1)
    img = np.zeros((s, s, 3), dtype=np.uint8)
    if args.parts and t.part_of_face is not None:
        palette = np.array(
            [[200, 160, 120], [230, 200, 170], [240, 120, 60], [80, 160, 240], [160, 80, 220],
             [230, 60, 90], [120, 200, 120], [60, 60, 60], [140, 40, 40]] * 4
        )  # fmt: skip
        base = palette[t.part_of_face] * shade[:, None]
    else:
        base = np.repeat(shade[:, None] * 200, 3, 1)
    img[fid >= 0] = base[fid[fid >= 0]].astype(np.uint8)
    if t.landmarks is not None and not args.no_landmarks:
        contours = json.loads(CONTOURS.read_text())["groups"]
        pos = t.landmark_positions(v)
        p2 = np.stack(
            [
                (pos[:, 0] - centre[0]) / half * s / 2 + s / 2,
                s / 2 - (pos[:, 1] - centre[1]) / half * s / 2,
            ],
            1,
        )
        row = {int(i): k for k, i in enumerate(t.landmarks.ids)}
        for group, pairs in contours.items():
            for a, b in pairs:
                draw_line(img, p2[row[a]], p2[row[b]], COLOURS[group])
        for pid, colour in PUPILS.items():
            x, y = np.round(p2[row[pid]]).astype(int)
            img[y - 2 : y + 2, x - 2 : x + 2] = colour
    write_image(args.out, img)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
