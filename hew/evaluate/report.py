"""``hew eval``: a mesh's quality against its template (self-intersections, flips, triangle quality,
landmark drift, the face check, CLIP score) as a table or JSON.
"""

from __future__ import annotations

# ---- hew eval ------------------------------------------------------------------------------

EVAL_JSON_DOC = """\
JSON keys (schema "hew.eval/1"; statistics objects hold min, p05, median, mean, p95, max;
a value that is not finite, e.g. the aspect ratio of a zero-area face, is null):
  schema                        "hew.eval/1"
  mesh                          {path, vertices, faces}
  self_intersection             {ratio, faces, pairs, degenerate_faces}: faces in any
                                intersecting pair / all faces (libigl/CGAL's definition)
  aspect_ratio                  statistics of circumradius / (2 inradius), 1 = equilateral
  degenerate_faces              faces of zero area
  template                      null, or {source, flipped_faces, flipped_ratio,
                                area_ratio (statistics of area / template area),
                                aspect_ratio (statistics on the template), landmark_drift,
                                face_check}
  template.landmark_drift       null, or {landmarks, mean, rms, max, mean_relative,
                                rms_relative, max_relative}: distances in mesh units, relative
                                = divided by the template's bounding-box diagonal
  template.face_check           null (no landmarks), or {face_found, resolution, views, error}:
                                MediaPipe on shaded renders (front, +-45 degrees) against the
                                template's landmarks projected there; per view face_found,
                                confidence, error_median / error_p90 (over the detected
                                interocular distance) and in pixels; face_found null with
                                "unavailable" where mediapipe is not installed
  clip                          null, or {model, prompt, views, resolution, geometry,
                                appearance}: mean CLIP score, 100 * max(cos, 0), of the views
                                shaded with a uniform albedo (geometry) and textured
                                (appearance; null without a texture)
"""


def _load_eval_mesh(path: str) -> dict:
    """{"vertices", "faces", "uv", "uv_faces", "texture" (array or None)} of a mesh file, vertex
    order kept and nothing repaired (the mesh is measured as it is)."""

    import numpy as np

    from hew.mesh.io import input_file

    file = input_file(path, "mesh file")
    suffix = file.suffix.lower()
    if suffix == ".npz":
        from hew.templates import HeadTemplate

        t = HeadTemplate.load_npz(file)
        return {"vertices": t.vertices, "faces": t.faces, "uv": t.uv, "uv_faces": t.uv_faces,
                "texture": t.material.texture}
    if suffix == ".obj":
        from hew.mesh.io import read_image, read_obj

        m = read_obj(file)
        m["texture"] = read_image(m["texture"]) if m["texture"] and m["texture"].exists() else None
        return m
    import trimesh

    try:
        if suffix == ".glb":  # a hew GLB's eyes and teeth are not part of the measured head
            from hew.templates.accessories import drop_glb_accessories

            loaded = trimesh.load(str(file), process=False, maintain_order=True)
            if isinstance(loaded, trimesh.Scene):
                loaded = drop_glb_accessories(loaded, file).to_mesh()
        else:
            loaded = trimesh.load(str(file), process=False, maintain_order=True, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"{file}: trimesh could not read it ({exc})") from exc
    if len(loaded.faces) == 0:  # force="mesh" drops a point cloud's points: say what it is
        from hew.mesh.validate import point_cloud_error

        raw = trimesh.load(str(file), process=False)
        if isinstance(raw, trimesh.PointCloud) and len(raw.vertices):
            raise point_cloud_error(file, len(raw.vertices))
    uv = texture = None
    visual = getattr(loaded, "visual", None)
    if getattr(visual, "kind", None) == "texture" and visual.uv is not None:
        uv = np.asarray(visual.uv, dtype=np.float64)
        image = getattr(visual.material, "image", None) or getattr(
            visual.material, "baseColorTexture", None
        )
        texture = None if image is None else np.asarray(image.convert("RGB"))
    faces = np.asarray(loaded.faces, dtype=np.int64)
    return {"vertices": np.asarray(loaded.vertices, dtype=np.float64), "faces": faces,
            "uv": uv, "uv_faces": faces if uv is not None else None, "texture": texture}


def evaluate_mesh(
    mesh_path: str,
    template: str | None = None,
    prompt: str | None = None,
    clip: str | None = None,
    views: int = 20,
    resolution: int = 512,
    device: str | None = None,
) -> dict:
    """The report ``hew eval`` prints, as a dict with the keys in ``EVAL_JSON_DOC``."""
    import numpy as np

    from hew.evaluate import drift as drift_metrics
    from hew.guidance import clip as clip_metrics
    from hew.mesh import quality as mesh_quality

    if prompt is not None and clip is None:
        raise ValueError(
            "--prompt needs --clip MODEL: a local CLIP directory or a cached hub id such as "
            "openai/clip-vit-base-patch32"
        )
    if clip is not None and prompt is None:
        raise ValueError("--clip needs --prompt TEXT to score the views against")
    mesh = _load_eval_mesh(mesh_path)
    v, f = mesh["vertices"], mesh["faces"]
    si = mesh_quality.self_intersections(v, f, device)
    quality = mesh_quality.triangle_quality(v, f, device=device)
    report: dict = {
        "schema": "hew.eval/1",
        "mesh": {"path": str(mesh_path), "vertices": int(len(v)), "faces": int(len(f))},
        "self_intersection": {
            "ratio": si.ratio,
            "faces": int(si.face_mask.sum()),
            "pairs": si.num_pairs,
            "degenerate_faces": si.num_degenerate,
        },
        "aspect_ratio": quality["aspect_ratio"],
        "degenerate_faces": quality["degenerate_faces"],
        "template": None,
        "clip": None,
    }
    if template is not None:
        from hew.templates import get_template

        t = get_template(template)
        if t.vertices.shape != np.shape(v) or not np.array_equal(t.faces, f):
            raise ValueError(
                f"{mesh_path} ({len(v)} vertices, {len(f)} faces) does not have the topology of "
                f"template {template!r} ({t.num_vertices} vertices, {t.num_faces} faces, the "
                "same faces in the same order); compare a mesh deformed from that template "
                "(an OBJ written by hew keeps it)"
            )
        q = mesh_quality.triangle_quality(v, f, t.vertices, device)
        drift = None
        if t.landmarks is not None and np.any(t.landmarks.faces >= 0):
            on_surface = t.landmarks.faces >= 0
            d = drift_metrics.landmark_drift(
                v, f, t.vertices, t.landmarks.faces[on_surface],
                t.landmarks.barycentric[on_surface],
            )
            drift = {"landmarks": int(on_surface.sum())}
            drift.update({k: d[k] for k in ("mean", "rms", "max")})
            drift.update({k: d[k] for k in ("mean_relative", "rms_relative", "max_relative")})
        report["template"] = {
            "source": str(template),
            "flipped_faces": q["flipped_faces"],
            "flipped_ratio": q["flipped_ratio"],
            "area_ratio": q["area_ratio"],
            "aspect_ratio": q["template_aspect_ratio"],
            "landmark_drift": drift,
            "face_check": None,
        }
        if t.landmarks is not None:
            from hew.landmarks.mesh import face_check_or_reason

            report["template"]["face_check"] = face_check_or_reason(t, v)
    if prompt is not None:
        tdev = device
        if device is not None:
            from hew.device import torch_device

            tdev = torch_device(device)
        scorer = clip_metrics.load_clip(clip, device=tdev)
        images = clip_metrics.clip_views(
            v, f, views=views, resolution=resolution, uv=mesh["uv"], uv_faces=mesh["uv_faces"],
            texture=mesh["texture"], device=tdev,
        )
        report["clip"] = {
            "model": str(clip),
            "prompt": prompt,
            "views": views,
            "resolution": resolution,
            "geometry": float(scorer.score(images["geometry"], prompt).mean()),
            "appearance": (
                float(scorer.score(images["appearance"], prompt).mean())
                if "appearance" in images
                else None
            ),
        }
    from hew.run.outputs import json_safe

    return json_safe(report)


def _face_check_text(check: dict) -> str:
    """One line for ``hew.landmarks.face_check``'s result."""
    if check.get("face_found") is None:
        return f"n/a ({check.get('unavailable', 'not run')})"
    views = ", ".join(
        f"{v['azimuth']:+.0f}°: " + (f"{100 * v['error_median']:.1f} %" if v["face_found"]
                                     else "no face") for v in check["views"])
    return (f"face {'found in every view' if check['face_found'] else 'NOT found'}; landmark "
            f"error / interocular ({views})")


def format_eval_table(report: dict) -> str:
    """The human-readable form of an ``evaluate_mesh`` report."""

    def num(x, fmt=".4g"):
        return "n/a" if x is None else format(x, fmt)

    def stats(s):
        return (f"median {num(s['median'])}  mean {num(s['mean'])}  p05 {num(s['p05'])}  "
                f"p95 {num(s['p95'])}  max {num(s['max'])}")

    m, si = report["mesh"], report["self_intersection"]
    rows = [
        ("mesh", f"{m['path']}  ({m['vertices']} vertices, {m['faces']} faces)"),
        ("self-intersection", f"{100 * si['ratio']:.2f} %  ({si['faces']} faces in "
                              f"{si['pairs']} intersecting pairs)"),
        ("aspect ratio", stats(report["aspect_ratio"])),
        ("degenerate faces", str(report["degenerate_faces"])),
    ]
    t = report["template"]
    if t is not None:
        rows += [
            ("template", t["source"]),
            ("flipped faces", f"{t['flipped_faces']}  ({100 * t['flipped_ratio']:.2f} %)"),
            ("area / template", stats(t["area_ratio"])),
            ("template aspect", stats(t["aspect_ratio"])),
        ]
        d = t["landmark_drift"]
        rows.append(
            ("landmark drift", "n/a (the template has no landmarks)" if d is None else
             f"mean {num(d['mean'])}  rms {num(d['rms'])}  max {num(d['max'])}  "
             f"({100 * d['mean_relative']:.2f} % / {100 * d['max_relative']:.2f} % of the "
             f"bounding-box diagonal, {d['landmarks']} landmarks)")
        )
        if t.get("face_check") is not None:
            rows.append(("face check", _face_check_text(t["face_check"])))
    c = report["clip"]
    if c is not None:
        rows += [
            ("CLIP model", f"{c['model']}  ({c['views']} views at {c['resolution']}px)"),
            ("CLIP geometry", num(c["geometry"], ".2f")),
            ("CLIP appearance", "n/a (no texture)" if c["appearance"] is None
             else num(c["appearance"], ".2f")),
        ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
