"""A fit's metrics, warnings, preview renders and output files."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from hew import objectives as L
from hew.fit.align import FitError, Similarity, _landmark_pairs
from hew.fit.images import _resize
from hew.fit.loop import FitConfig, FitResult, ReferenceViews
from hew.run.outputs import (
    RunFolder,
    avatar_template,
    render_turntable,
    shaded_views,
    write_avatar,
    write_config,
    write_metrics,
)

__all__ = [
    "fit_metrics",
    "fit_warnings",
    "write_fit_outputs",
    "render_preview",
]


# --------------------------------------------------------------------------------------------
# Metrics and outputs


def fit_metrics(template, vertices: np.ndarray, *, target: tuple | None = None,
                reference: ReferenceViews | None = None, true_landmarks: dict | None = None,
                alignment: Similarity | None = None, samples: int = 20000) -> dict:
    """What ``metrics.json`` holds (template frame; see README.md, "Fitting"):
    chamfer (symmetric, exact point-to-surface, and divided by the target's head height along
    +y), normal consistency, self-intersection ratio, flipped faces, landmark drift against the
    template, landmark error against ``true_landmarks`` when known, and the silhouette IoU over
    the reference views."""
    from hew.evaluate import drift
    from hew.mesh import quality

    v = np.asarray(vertices, np.float64)
    f = template.faces
    out: dict = {"vertices": int(len(v)), "faces": int(len(f))}
    si = quality.self_intersections(v, f)
    out["self_intersection"] = {"ratio": si.ratio, "faces": int(si.face_mask.sum()),
                                "pairs": si.num_pairs}
    t_si = quality.self_intersection_ratio(template.vertices, f)
    out["self_intersection"]["template_ratio"] = t_si
    flipped = quality.flipped_faces(v, f, template.vertices)
    out["flipped_faces"] = int(flipped.sum())
    if target is not None:
        tv, tf = target
        tv = alignment.apply(tv) if alignment is not None else np.asarray(tv, np.float64)
        height = float(tv[:, 1].max() - tv[:, 1].min())
        c = L.chamfer_distance(v, f, tv, tf, samples=samples)
        start = L.chamfer_distance(template.vertices, f, tv, tf, samples=samples)
        out["chamfer"] = {
            "symmetric": c["chamfer"], "relative": c["chamfer"] / height,
            "avatar_to_target": c["a_to_b"], "target_to_avatar": c["b_to_a"],
            "p95": max(c["a_to_b_p95"], c["b_to_a_p95"]),
            "head_height": height,
            "template_relative": start["chamfer"] / height,
        }
        out["normal_consistency"] = c["normal_consistency"]
        out["template_normal_consistency"] = start["normal_consistency"]
    if template.landmarks is not None and np.any(template.landmarks.faces >= 0):
        on = template.landmarks.faces >= 0
        d = drift.landmark_drift(v, f, template.vertices, template.landmarks.faces[on],
                                   template.landmarks.barycentric[on])
        out["landmark_drift"] = {k: d[k] for k in ("mean", "rms", "max", "mean_relative")}
        if true_landmarks is not None:
            rows, pos = _landmark_pairs(template, true_landmarks)
            if alignment is not None:
                pos = alignment.apply(pos)
            got = template.landmark_positions(v)[rows]
            start = template.landmark_positions()[rows]
            height = out.get("chamfer", {}).get("head_height", float(np.ptp(v[:, 1])))
            err = drift.landmark_error(got, pos, height)
            err0 = drift.landmark_error(start, pos, height)
            out["landmark_error"] = {"mean": err["mean"], "max": err["max"],
                                     "mean_relative": err["mean_relative"],
                                     "template_mean_relative": err0["mean_relative"]}
    if reference is not None:
        out["silhouette_iou"] = _silhouette_iou(template, v, reference)
    if template.landmarks is not None:
        from hew.landmarks.mesh import face_check_or_reason

        out["face_check"] = face_check_or_reason(template, v)
    return out


# A fit that converged overlaps its reference silhouettes by 0.9 or more (the tests' fits reach
# 0.95); below this, the cameras, masks or alignment are likely wrong.
LOW_SILHOUETTE_IOU = 0.8


def fit_warnings(metrics: dict) -> list[str]:
    """What a user must hear about a finished fit's ``metrics`` (empty when it looks right)."""
    iou = metrics.get("silhouette_iou")
    if iou is not None and iou < LOW_SILHOUETTE_IOU:
        # a mesh target (it has a chamfer) has no cameras to check: its views are ours
        advice = ("the target may hold more than a head (shoulders, a bust's base, a body): "
                  "cut it below the chin and neck, check the placement in alignment.json, or "
                  "run more --steps" if "chamfer" in metrics else
                  "check the cameras (convention, world_to_camera vs camera_to_world, "
                  "intrinsics in pixels) and the masks, or run more --steps")
        return [f"the avatar's silhouettes overlap the reference views by IoU {iou:.2f} only "
                f"(a fit reaches {LOW_SILHOUETTE_IOU} or more): {advice}"]
    return []


@torch.no_grad()
def _silhouette_iou(template, vertices: np.ndarray, reference: ReferenceViews) -> float:
    dev = reference.mask.device
    v = torch.as_tensor(vertices, dtype=torch.float32, device=dev)
    f = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
    ious = []
    for start in range(0, len(reference), 8):
        idx = torch.arange(start, min(start + 8, len(reference)))
        cams, ref = reference.select(idx)
        cov = L.render_geometry(v, f, cams, reference.resolution)["coverage"] > 0.5
        tgt = ref["mask"] > 0.5
        inter = (cov & tgt).sum((1, 2, 3)).float()
        union = (cov | tgt).sum((1, 2, 3)).float().clamp_min(1)
        ious.append(inter / union)
    return float(torch.cat(ious).mean())


def render_preview(template, vertices: np.ndarray, target: tuple | None, path: Path,
                   resolution: int = 256, reference: ReferenceViews | None = None) -> Path:
    """A grid PNG: the template, the target (or the reference masks) and the avatar from the
    front, three-quarter, side and back, shaded with a uniform albedo."""
    from hew.mesh.io import write_image
    from hew.render.cameras import orbit_cameras

    lo, hi = template.vertices.min(0), template.vertices.max(0)
    dist = 0.5 * float(np.linalg.norm(hi - lo)) / math.sin(math.radians(15.0)) * 1.05
    cams = orbit_cameras([0.0, 40.0, 90.0, 180.0], 10.0, dist, 30.0,
                         (0.5 * (lo + hi)).astype(np.float32), near=dist * 0.2, far=dist * 4)
    from hew.templates.accessories import display_parts

    parts = display_parts(template.accessories) if template.accessories else None
    rows = [shaded_views(template.vertices, template.faces, cams, resolution, accessories=parts)]
    if target is not None:
        rows.append(shaded_views(target[0], target[1], cams, resolution))
    elif reference is not None:
        k = min(4, len(reference))
        m = reference.mask[:k].cpu().numpy()
        m = _resize(np.concatenate(list(m), axis=1), resolution, resolution * k)
        row = np.ones((1, resolution, resolution * 4, 3), np.float32)
        row[0, :, : resolution * k] = 1.0 - 0.7 * m
        rows.append(row.reshape(1, resolution, 4, resolution, 3).transpose(0, 2, 1, 3, 4)[0])
    placed = None
    if template.accessories:  # the eyes and teeth follow the avatar (display only)
        from hew.templates.accessories import place_accessories

        placed = display_parts(place_accessories(template, vertices))
    rows.append(shaded_views(vertices, template.faces, cams, resolution, accessories=placed))
    grid = np.concatenate([np.concatenate(list(r), axis=1) for r in rows], axis=0)
    write_image(path, grid)
    return path


def write_fit_outputs(result: FitResult, template, out: str | Path, *,
                      config: FitConfig | None = None, target: tuple | None = None,
                      true_landmarks: dict | None = None, turntable: bool = True,
                      force: bool = False, extra: dict | None = None,
                      started: float | None = None,
                      files: Callable[[Path], object] | None = None,
                      inputs: Sequence[str | Path | None] = ()) -> dict:
    """Write the avatar and its reports as a run in ``out`` (see the module notes; staged
    beside it and renamed into place when complete, ``hew.run.outputs.RunFolder``) and return the
    metrics dict (also written to ``metrics.json``). ``files(folder)`` writes further files
    into the run (the demo's target). Refuses a finished run in ``out`` unless ``force``, and
    ``inputs`` that lie in ``out``."""
    with RunFolder(out, "fit", force=force, inputs=inputs, error=FitError) as run:
        return _write_fit_files(result, template, run.path, config, target, true_landmarks,
                                turntable, extra, started, files)


def _write_fit_files(result: FitResult, template, out: Path, config, target, true_landmarks,
                     turntable: bool, extra, started, files) -> dict:
    t0 = time.perf_counter()
    avatar = avatar_template(template, result.vertices)
    write_avatar(avatar, out)
    export_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = fit_metrics(template, result.vertices, target=target, reference=result.reference,
                    true_landmarks=true_landmarks, alignment=result.alignment)
    m.update(result.metrics)
    m["final_losses"] = result.history[-1] if result.history else {}
    m["alignment"] = {"target_to_template": None if result.alignment is None
                      else result.alignment.to_json(), **result.alignment_info}
    m["timings"] = {"fit_seconds": result.seconds, "export_seconds": export_seconds,
                    "metrics_seconds": time.perf_counter() - t0}
    if extra:
        m.update(extra)
    (out / "alignment.json").write_text(json.dumps(m["alignment"], indent=2))
    render_target = None
    if target is not None:
        render_target = (result.alignment.apply(target[0]) if result.alignment is not None
                         else target[0], target[1])
    t0 = time.perf_counter()
    render_preview(template, result.vertices, render_target, out / "preview.png",
                   reference=result.reference if target is None else None)
    if turntable:
        from hew.templates.accessories import display_parts

        render_turntable(result.vertices, template.faces, out / "turntable.gif",
                         accessories=display_parts(avatar.accessories))
    m["timings"]["preview_seconds"] = time.perf_counter() - t0
    if started is not None:
        m["timings"]["total_seconds"] = time.perf_counter() - started
    if config is not None:
        write_config(out, config.to_json())
    if files is not None:
        files(out)
    write_metrics(out, m)
    return m
