"""Mesh-quality ablation (the paper's Table 2, "Self-Intersection" column): the same fit under
identical noisy gradients for the four deformation parameterisations.

The problem: the built-in MakeHuman head fitted to the demo character (``hew.run.demo``), aligned
once, with the same reference views, cameras, losses, step count and seeds for every mode. SDS
hands the renderer a per-pixel gradient that is mostly noise (``w(t) (eps_hat - eps)``); it is
emulated by adding ``sum(noise * normal_image)`` to the loss, with ``noise`` ~ N(0, sigma²) per
pixel drawn from a generator seeded by the step number, so every mode receives exactly the same
image-space noise at every step. ``sigma = noise / (B H W)`` makes ``--noise`` the noise's
standard deviation relative to the scale of a per-pixel mean loss gradient.

Modes: ``displacement`` (per-vertex offsets, as TADA), ``j`` (Jacobians only), ``s`` (isotropic
scalar field S J) and ``jw`` (H = W J, HeadEvolver). Reported per mode: self-intersection ratio
(faces in an intersecting pair / faces, libigl's definition), chamfer / head height, normal
consistency, flipped faces, landmark error. Prints a table and writes JSON.

    python bench/ablation.py --steps 300 --noise 20 --json bench/ablation.json [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

PAPER = {"TADA (vertex displacement)": 14.22, "TextDeformer (J)": 2.19,
         "HeadEvolver (J+W)": 2.08}
MODES = ("displacement", "j", "s", "jw")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--noise", type=float, default=20.0,
                    help="image-space gradient noise, relative to a mean loss gradient (20)")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--views-per-step", type=int, default=4)
    ap.add_argument("--lr-j", type=float, default=0.003)
    ap.add_argument("--lr-w", type=float, default=0.005)
    ap.add_argument("--lr-offsets", type=float, default=0.0005,
                    help="displacement lr, relative to the bounding-box diagonal (0.0005)")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--penetration", type=float, default=1.0,
                    help="weight of the fit's penetration term (1; 0 compares the "
                    "parameterisations alone)")
    ap.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="bench/ablation.json")
    args = ap.parse_args(argv)

    import warp as wp

    from hew import fit
    from hew.device import torch_device
    from hew.run.demo import demo_character
    from hew.templates import get_template

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    template = get_template("makehuman")
    character = demo_character(template)
    tv, tf = fit.check_target_mesh(character["vertices"], character["faces"])
    alignment, _ = fit.align_similarity(template.vertices, template.faces, tv, tf, rng=args.seed)
    aligned = alignment.apply(tv)
    dev = torch_device(args.device)
    base = fit.FitConfig.from_dict({
        "steps": args.steps, "resolution": args.resolution,
        "views_per_step": args.views_per_step, "deformation.lr_j": args.lr_j,
        "deformation.lr_w": args.lr_w, "deformation.lr_offsets": args.lr_offsets,
        "regularizers.penetration": args.penetration, "seed": args.seed,
        "device": args.device})
    cams = fit.head_cameras(np.concatenate([template.vertices, aligned]), base.views, args.seed,
                            base.cameras.elevation_range, base.cameras.azimuth_range,
                            base.cameras.fov, device=dev)
    reference = fit.render_reference_views(aligned, tf, cams, base.resolution)
    truth = {"ids": character["landmarks"]["ids"],
             "positions": np.asarray(character["landmarks"]["positions"])}
    b, h, w = args.views_per_step, args.resolution, args.resolution
    sigma = args.noise / (b * h * w)

    def noise_term(step, rendered, _cams):
        gen = torch.Generator().manual_seed(10_000 + step)
        noise = torch.randn(rendered["normals"].shape, generator=gen).to(dev) * sigma
        return (rendered["normals"] * noise).sum()

    rows = []
    for mode in args.modes.split(","):
        cfg = fit.FitConfig.from_dict({**base.to_dict(), "deformation.mode": mode})
        start = time.perf_counter()
        result = fit.fit_views(template, reference, cfg, extra_loss=noise_term, progress=True)
        seconds = time.perf_counter() - start
        m = fit.fit_metrics(template, result.vertices, target=(tv, tf), true_landmarks=truth,
                            alignment=alignment, samples=10000)
        rows.append({"mode": mode, "self_intersection": m["self_intersection"]["ratio"],
                     "chamfer_relative": m["chamfer"]["relative"],
                     "normal_consistency": m["normal_consistency"],
                     "flipped_faces": m["flipped_faces"],
                     "landmark_error_relative": m["landmark_error"]["mean_relative"],
                     "seconds": seconds})
    print(f"\nablation: {args.steps} steps, noise {args.noise:g}, {args.resolution}px, "
          f"{args.views_per_step} views/step, device {dev}")
    print(f"{'mode':14s} {'self-int. %':>11s} {'chamfer/h %':>11s} {'normal cons.':>12s} "
          f"{'flipped':>7s} {'lmk err %':>9s} {'s':>7s}")
    for r in rows:
        print(f"{r['mode']:14s} {100 * r['self_intersection']:11.2f} "
              f"{100 * r['chamfer_relative']:11.3f} {r['normal_consistency']:12.4f} "
              f"{r['flipped_faces']:7d} {100 * r['landmark_error_relative']:9.2f} "
              f"{r['seconds']:7.1f}")
    print("paper, Table 2 (self-intersection, text-guided):",
          ", ".join(f"{k} {v:.2f} %" for k, v in PAPER.items()))
    report = {"schema": "hew.bench.ablation/1", "args": vars(args), "device": str(dev),
              "host": platform.node(), "rows": rows, "paper_self_intersection_percent": PAPER}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
