"""Blendshapes that survive: the self-intersection of every blendshape at weight 1, on the
template and on an avatar, with a contact sheet of the avatar's shapes to look at.

    python bench/blendshapes.py                                    # the built-in template
    python bench/blendshapes.py --avatar demo/avatar.glb --sheet sheet.png --json out.json

Self-intersection is ``hew.mesh.quality.self_intersections`` (the faces ``hew eval`` counts,
equal to libigl's ``remesh_self_intersections``), in percent of the faces. The avatar's shapes
are read back from its exported GLB (the morph targets a viewer applies, welded to the template's
vertex order through ``_HEW_VERTEX``); ``--transfer`` carries the template's shapes onto the
avatar's neutral mesh here instead (``hew.templates.transfer_blendshapes``). ``mouthClose`` is
ARKit's lip closure over an open jaw, a corrective of ``jawOpen``: it is measured and drawn as
``jawOpen + mouthClose`` (alone, at weight 1, it pushes the lower lip up through the upper one
by the jaw's whole travel; ``--alone`` measures it so).

Columns: ``template`` and ``avatar`` (percent of faces), ``added``: faces that intersect under
the shape and not in the neutral avatar (percent), so that intersections the neutral fit already
has are told apart from those the shape brings.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew.mesh.io import read_glb_template  # noqa: E402
from hew.mesh.quality import self_intersections  # noqa: E402
from hew.templates import get_template  # noqa: E402
from hew.templates.makehuman import arkit_pose  # noqa: E402


def posed(vertices: np.ndarray, shapes: dict, name: str, alone: bool) -> np.ndarray:
    """``vertices`` with blendshape ``name`` at weight 1 (with the shapes it corrects)."""
    parts = (name,) if alone else arkit_pose(name)
    return vertices + sum(shapes[p] for p in parts)


def label(name: str, alone: bool) -> str:
    return name if alone else " + ".join(arkit_pose(name))


def face_vertices(template) -> np.ndarray:
    """Vertices of the face parts (eyes, nose, lips) that frame the contact sheet's views."""
    names = [n for n in ("eyes", "nose", "lips") if n in (template.part_names or [])]
    if template.part_of_face is None or not names:
        return np.arange(len(template.vertices))
    ids = [template.part_names.index(n) for n in names]
    return np.unique(template.faces[np.isin(template.part_of_face, ids)])


def contact_sheet(template, neutral, shapes, names, values, path, *, alone: bool,
                  size: int = 200, columns: int = 4) -> Path:
    """A PNG: per shape a front and a 40° view of the face (uniform albedo), its name and
    the avatar's self-intersection written above."""
    from PIL import Image, ImageDraw

    from hew.run.outputs import framing_cameras, image_grid, shaded_views

    focus = face_vertices(template)
    lo, hi = neutral[focus].min(0), neutral[focus].max(0)
    # Frame the eyes, nose and lips with room for the open jaw below them (framing_cameras fits
    # the box's bounding sphere; the face is about as wide as this box is tall).
    height = (hi - lo)[1]
    box = np.stack([lo - [0.0, 0.5 * height, 0.0], hi + [0.0, 0.05 * height, 0.0]])
    box[:, 0] = 0.5 * (lo[0] + hi[0]) + np.array([-0.3, 0.3]) * (hi - lo)[0]
    cams = framing_cameras(box, [0.0, 40.0], elevation=5.0, fov=30.0)
    tiles = []
    for name in ["neutral", *names]:
        v = neutral if name == "neutral" else posed(neutral, shapes, name, alone)
        views = shaded_views(v, template.faces, cams, size)
        tile = Image.fromarray(np.round(255 * image_grid([views])).astype(np.uint8))
        text = "neutral" if name == "neutral" else f"{label(name, alone)}  {values[name]:.2f} %"
        ImageDraw.Draw(tile).text((4, 2), text, fill=(200, 0, 0))
        tiles.append(np.asarray(tile, np.float32) / 255)
    blank = np.ones_like(tiles[0])
    tiles += [blank] * (-len(tiles) % columns)
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    from hew.mesh.io import write_image

    write_image(path, np.concatenate(rows, axis=0))
    return Path(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--template", default="makehuman")
    ap.add_argument("--avatar", type=Path, help="avatar.glb of a hew run (or its folder)")
    ap.add_argument("--character", action="store_true",
                    help="as avatar, the demo's character on the template's own vertices "
                    "(hew.run.demo.demo_head: the fit's ideal result), shapes transferred here")
    ap.add_argument("--transfer", action="store_true",
                    help="transfer the template's shapes onto the avatar's neutral mesh here "
                    "instead of reading the GLB's morph targets")
    ap.add_argument("--names", nargs="*", help="only these blendshapes (default: all)")
    ap.add_argument("--alone", action="store_true", help="mouthClose without jawOpen")
    ap.add_argument("--sheet", type=Path, help="contact sheet PNG of the avatar's shapes")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    template = get_template(args.template)
    names = args.names or list(template.blendshapes)
    unknown = [n for n in names if n not in template.blendshapes]
    if unknown:
        raise SystemExit(f"unknown blendshapes {unknown}; {args.template} has "
                         f"{', '.join(template.blendshapes)}")
    t0 = time.perf_counter()
    rows = {n: {"template": 100 * self_intersections(
        posed(template.vertices, template.blendshapes, n, args.alone), template.faces).ratio}
        for n in names}
    result = {"template": args.template, "neutral_template": 100 * self_intersections(
        template.vertices, template.faces).ratio, "shapes": rows}
    if args.avatar and args.character:
        raise SystemExit("give --avatar or --character, not both")
    if args.character:
        from hew.run.demo import demo_head

        args.transfer = True
        path, neutral, shapes = "demo character (hew.run.demo.demo_head)", demo_head(template), {}
    elif args.avatar:
        path = args.avatar / "avatar.glb" if args.avatar.is_dir() else args.avatar
        if not path.is_file():
            raise SystemExit(f"no avatar GLB at {path}: give the avatar.glb of a hew run")
        try:
            avatar = read_glb_template(path)
        except ValueError as exc:  # ExportError: a file hew did not write, or not a GLB
            raise SystemExit(str(exc)) from None
        if len(avatar.vertices) != len(template.vertices):
            raise SystemExit(f"{path}: has {len(avatar.vertices)} vertices, the template "
                             f"{len(template.vertices)}: give an avatar of this template "
                             "(--template)")
        neutral, shapes = avatar.vertices.astype(np.float64), avatar.blendshapes
    if args.avatar or args.character:
        if args.transfer:
            from hew.templates import transfer_blendshapes

            needed = sorted({p for n in names for p in arkit_pose(n)})
            shapes = transfer_blendshapes(template, neutral, names=needed)
        base = self_intersections(neutral, template.faces).face_mask
        result["avatar"] = str(path)
        result["neutral_avatar"] = 100 * float(base.mean())
        for n in names:
            pose = posed(neutral, shapes, n, args.alone)
            mask = self_intersections(pose, template.faces).face_mask
            rows[n]["avatar"] = 100 * float(mask.mean())
            rows[n]["added"] = 100 * float((mask & ~base).mean())
    result["seconds"] = time.perf_counter() - t0

    avatar = "avatar" in result
    head = f"{'shape':34s} {'template':>8s}" + (f" {'avatar':>8s} {'added':>8s}" if avatar
                                                 else "")
    print(head)
    print(f"{'neutral':34s} {result['neutral_template']:8.2f}" + (
        f" {result['neutral_avatar']:8.2f}" if avatar else ""))
    for n in names:
        r = rows[n]
        extra = f" {r['avatar']:8.2f} {r['added']:8.2f}" if avatar else ""
        print(f"{label(n, args.alone):34s} {r['template']:8.2f}{extra}")
    worst = max(names, key=lambda n: rows[n]["template"])
    print(f"template: worst {label(worst, args.alone)} {rows[worst]['template']:.2f} %")
    if avatar:
        gap = max(names, key=lambda n: rows[n]["avatar"] - rows[n]["template"])
        print(f"avatar - template: worst {label(gap, args.alone)} "
              f"{rows[gap]['avatar'] - rows[gap]['template']:+.2f} points "
              f"(neutral avatar {result['neutral_avatar']:.2f} %)")
    print(f"{result['seconds']:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.sheet:
        if not avatar:
            neutral, shapes = template.vertices, template.blendshapes
        values = {n: rows[n]["avatar" if avatar else "template"] for n in names}
        print("wrote", contact_sheet(template, neutral, shapes, names, values, args.sheet,
                                     alone=args.alone))


if __name__ == "__main__":
    main()
