"""Fit the built-in head to a scan through the Python API (what ``hew fit --target`` does).

    python examples/fit_scan.py SCAN.obj --out fitted/      # any mesh: .obj .ply .off .stl .glb
    python examples/fit_scan.py --demo --out fitted/        # the built-in demo character

Steps: load the template and the scan, align the scan into the template's frame (similarity:
scale, rotation, translation), optimise the Jacobians J and per-face scales W against rendered
silhouettes and normal images, then export the avatar with its UVs, rig, landmarks and
transferred blendshapes, plus metrics.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import trimesh

from hew import fit
from hew.components import ReferenceTermsConfig
from hew.templates import get_template


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scan", nargs="?", help="target mesh")
    ap.add_argument("--demo", action="store_true", help="use the built-in demo character")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    template = get_template("makehuman")  # HeadTemplate: vertices, faces, uv, landmarks, skin...
    if args.demo:
        from hew.run.demo import demo_character

        character = demo_character(template)
        vertices, faces = character["vertices"], character["faces"]
    elif args.scan:
        mesh = trimesh.load(args.scan, force="mesh", process=False)
        vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    else:
        ap.error("give a scan file or --demo")

    # 1. Alignment on its own (fit_mesh does this too; shown here to inspect it).
    alignment, info = fit.align_similarity(template.vertices, template.faces, vertices, faces)
    print(f"alignment: scale {alignment.scale:.4g}, residual {info['rms']:.4g} "
          f"({info['method']})")

    # 2. The fit: FitConfig holds every option: steps, resolution, ... and its components
    # (deformation: mode and learning rates; cameras; regularizers; reference: the weights).
    # A config file's form does the same: FitConfig.from_dict({"reference.normal": 0.5, ...}).
    config = fit.FitConfig(steps=args.steps, device=args.device,
                           reference=ReferenceTermsConfig(silhouette=1.0, normal=0.5))
    result = fit.fit_mesh(template, vertices, faces, config)
    print(f"fit: {len(result.history)} steps in {result.seconds:.1f} s, final losses "
          f"{result.history[-1]}")

    # 3. The avatar as a HeadTemplate (blendshapes transferred, joints moved), and every output.
    avatar = fit.avatar_template(template, result.vertices)
    print(f"avatar: {avatar.num_vertices} vertices, {len(avatar.blendshapes)} blendshapes")
    metrics = fit.write_fit_outputs(result, template, args.out, config=config,
                                    target=(vertices, faces), force=True)
    print(json.dumps({k: metrics[k] for k in ("chamfer", "normal_consistency",
                                              "self_intersection")}, indent=2))


if __name__ == "__main__":
    main()
