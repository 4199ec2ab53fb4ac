"""An image target: views read from image files and a JSON camera spec, checked, aligned to the
template (:func:`align_to_images`) and fitted (:func:`fit_images`).
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from hew import objectives as L
from hew.device import torch_device
from hew.fit.align import FitError, Similarity, _json_kind, _read_json, robust_umeyama
from hew.fit.loop import FitConfig, FitResult, ReferenceViews, _progress, fit_views

__all__ = [
    "check_image_views",
    "load_image_target",
    "align_to_images",
    "fit_images",
]


# --------------------------------------------------------------------------------------------
# Posed images


def _read_float_image(path: Path) -> np.ndarray:
    """[H, W, C] float32 (uint8 files scaled to [0, 1]; .npy arrays as stored)."""
    if path.suffix.lower() == ".npy":
        try:
            a = np.load(path, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError, TypeError) as exc:
            raise FitError(f"cannot read {path} as a numeric .npy array ({exc})") from exc
        if a.ndim not in (2, 3):
            raise FitError(f"{path}: an image array must be [H, W] or [H, W, C], got {a.shape}")
        return a[..., None] if a.ndim == 2 else a
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise FitError(f"cannot read image {path}: {buf.geterror()}")
    a = buf.get_pixels(oiio.FLOAT)
    return np.asarray(a, dtype=np.float32).reshape(buf.spec().height, buf.spec().width, -1)


def _resize(image: np.ndarray, height: int, width: int, nearest: bool = False) -> np.ndarray:
    t = torch.as_tensor(image, dtype=torch.float32).permute(2, 0, 1)[None]
    mode = "nearest" if nearest else "area"
    return torch.nn.functional.interpolate(t, size=(height, width), mode=mode)[0].permute(
        1, 2, 0).numpy()


def _intrinsics_projection(fx, fy, cx, cy, width, height, near, far) -> np.ndarray:
    """OpenGL projection [4, 4] of a pinhole camera in pixels with hew's image convention (row
    0 at the top). ``cx``, ``cy`` as OpenCV (and COLMAP's OPENCV/PINHOLE models) give them:
    pixel centres on whole numbers, so the first pixel's centre is (0, 0) and an image's
    centre is ((W - 1) / 2, (H - 1) / 2). hew's continuous pixel coordinates put pixel
    centres at half-integers (``Cameras.project``): u_hew = u_opencv + 0.5."""
    cx, cy = cx + 0.5, cy + 0.5
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * fx / width
    p[0, 2] = 1.0 - 2.0 * cx / width
    p[1, 1] = 2.0 * fy / height
    p[1, 2] = 2.0 * cy / height - 1.0
    p[2, 2] = (far + near) / (near - far)
    p[2, 3] = 2.0 * far * near / (near - far)
    p[3, 2] = -1.0
    return p


def _spec_number(entry: dict, key: str, where: str, default: float | None = None,
                 positive: bool = False) -> float:
    """``entry[key]`` as a finite float (``default`` when absent); FitError naming it else."""
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value) or (positive and value <= 0):
        raise FitError(f"{where}: {key!r} must be a finite{' positive' if positive else ''} "
                       f"number, got {_json_kind(value)} ({value!r})")
    return float(value)


def _spec_matrix(value, shape: tuple[int, ...], where: str, key: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise FitError(f"{where}: {key!r} must be {' x '.join(map(str, shape))} finite numbers, "
                       f"got {value!r:.80}")
    return a


def _view_file(directory: Path, value, where: str, key: str) -> Path:
    """A view's file named in cameras.json, which must lie inside ``directory``: a cameras.json
    written by someone else must not make hew read files elsewhere (``../``, absolute paths,
    symbolic links out)."""
    if not isinstance(value, str) or not value.strip():
        raise FitError(f"{where}: {key!r} must be a file name relative to {directory}, got "
                       f"{_json_kind(value)}")
    rel = Path(value)
    inside = not rel.is_absolute() and ".." not in rel.parts
    path = directory / rel
    if inside and path.exists():
        inside = path.resolve().is_relative_to(directory.resolve())
    if not inside:
        raise FitError(f"{where}: {key!r} {value!r} points outside {directory}; name files "
                       "inside the target folder (e.g. masks/000.png)")
    if not path.is_file():
        raise FitError(f"{where}: no {key} file at {path}")
    return path


MIN_VIEW_SPREAD_DEGREES = 5.0


def _mask_channel(image: np.ndarray) -> np.ndarray:
    """The mask [H, W, 1] of a mask file [H, W, C]: its alpha channel (grey + alpha, RGBA)
    when the alpha carries a silhouette, else its grey level (the mean of the colour
    channels). A fully opaque alpha carries nothing (many tools save grey masks as RGBA with
    alpha 1 everywhere), so the grey wins there."""
    c = image.shape[-1]
    if c in (2, 4):
        alpha = image[..., c - 1:]
        if float(alpha.min()) < 1.0:
            return alpha
        image = image[..., : c - 1]
    return image.mean(-1, keepdims=True)


def _view_image(directory: Path, value, where: str, size: tuple[int, int]) -> np.ndarray:
    """A view's photograph (or shaded render) [H, W, 3] in [0, 1], for landmark detection."""
    img = _read_float_image(_view_file(directory, value, where, "image"))
    if img.shape[:2] != size:
        raise FitError(f"{where}: the image {value} is {img.shape[1]}x{img.shape[0]}, its mask "
                       f"{size[1]}x{size[0]}; give them the same size")
    if img.shape[-1] in (2, 4):
        img = img[..., :-1]  # alpha dropped
    img = img[..., :3] if img.shape[-1] >= 3 else np.repeat(img[..., :1], 3, axis=-1)
    return np.clip(img, 0.0, 1.0)


def _mask_centroid_rays(ref: ReferenceViews) -> tuple[np.ndarray, np.ndarray]:
    """The ray through each view's mask centroid: origins [K, 3], unit directions [K, 3]
    (float64; views with an empty mask get NaN rows)."""
    h, w = ref.resolution
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    origins, dirs = ref.cameras.pixel_rays(h, w)
    o = np.full((len(ref), 3), np.nan)
    d = np.full((len(ref), 3), np.nan)
    for k in range(len(ref)):
        m = ref.mask[k, ..., 0].cpu()
        total = float(m.sum())
        if total <= 0:
            continue
        cy, cx = float((m * ys).sum() / total), float((m * xs).sum() / total)
        iy, ix = min(h - 1, int(round(cy))), min(w - 1, int(round(cx)))
        d[k] = dirs[k, iy, ix].cpu().double().numpy()
        o[k] = origins[k, iy, ix].cpu().double().numpy()
    return o, d


def _nearest_point(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point nearest (least squares) to lines ``origins + t dirs`` [K, 3] (NaN rows
    skipped), and the eigenvalues of the normal matrix sum(I - d d^T) (ascending): the smallest
    is 0 when the lines are parallel and the point's distance along them is undetermined."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for o, d in zip(origins, dirs, strict=True):
        if np.all(np.isfinite(d)):
            proj = np.eye(3) - np.outer(d, d)
            a += proj
            b += proj @ o
    return np.linalg.lstsq(a, b, rcond=None)[0], np.linalg.eigvalsh(a)


def check_image_views(ref: ReferenceViews, names: list[str], where: str) -> np.ndarray:
    """Refuse views that cannot fix a head's placement before any fitting: fewer than 2, all
    looking along nearly one direction, or a view that faces away from (or does not see) the
    point that the others' masks agree on. Returns that point (world frame) [3]."""
    if len(ref) < 2:
        raise FitError(f"{where}: {len(ref)} view: one silhouette does not fix the head's "
                       "distance, size or depth; give at least 2 views from different directions "
                       "(4 or more around the head fit well)")
    origins, dirs = _mask_centroid_rays(ref)
    center, eig = _nearest_point(origins, dirs)
    # Two lines at angle a give a smallest eigenvalue of 1 - cos(a).
    if eig[0] < 1.0 - math.cos(math.radians(MIN_VIEW_SPREAD_DEGREES)):
        raise FitError(f"{where}: the {len(ref)} views look at the subject along nearly one "
                       f"direction (less than {MIN_VIEW_SPREAD_DEGREES:g} degrees apart), so its "
                       "distance is undetermined; add views from other directions")
    clip = torch.cat([torch.as_tensor(center, dtype=torch.float32), torch.ones(1)])
    clip = torch.einsum("kij,kjl,l->ki", ref.cameras.projection.cpu(), ref.cameras.view.cpu(),
                        clip.to(ref.cameras.view.dtype))
    for k in range(len(ref)):
        ahead = float((center - origins[k]) @ dirs[k])
        x, y, wc = (float(c) for c in (clip[k, 0], clip[k, 1], clip[k, 3]))
        seen = wc > 0 and abs(x / wc) <= 1.0 and abs(y / wc) <= 1.0
        if ahead <= 0 or not seen:
            why = ("lies behind it: the camera looks away from the subject" if ahead <= 0
                   else "is outside its image")
            raise FitError(f"{where}: view {k} ({names[k]}): the point the views' masks agree "
                           f"on {why}; check its matrix (world_to_camera vs camera_to_world, the "
                           "convention) or remove the view")
    return center


def load_image_target(directory: str | Path, resolution: int = 128, device=None) -> dict:
    """Read a posed-image target (the format is in README.md, "Fitting"):
    ``DIR/cameras.json`` with ``views``, each naming a mask (and optionally a normal map and
    a depth map) with pinhole intrinsics and a world-to-camera matrix. Images are resized so
    their longer side is ``resolution`` (all views must share one size). Returns {"views":
    ReferenceViews in the cameras' world frame, "up", "front" (world directions or None),
    "names"}."""
    from hew.render.cameras import Cameras

    directory = Path(directory)
    if not directory.is_dir():
        raise FitError(f"{directory}: --target-images needs a folder holding cameras.json and "
                       "the masks (see README.md, 'Fitting from images')")
    spec_path = directory / "cameras.json"
    if not spec_path.is_file():
        what = "is a directory, not" if spec_path.is_dir() else "holds no"
        raise FitError(f"{directory} {what} cameras.json (see README.md, 'Fitting from images')")
    spec = _read_json(spec_path, "cameras.json")
    if not isinstance(spec, dict):
        raise FitError(f"{spec_path}: must hold a JSON object {{\"views\": [...], ...}}, got "
                       f"{_json_kind(spec)}")
    views = spec.get("views")
    if not isinstance(views, list) or not views:
        raise FitError(f"{spec_path}: 'views' must be a non-empty list")
    convention = spec.get("convention", "opencv")
    if convention not in ("opencv", "opengl"):
        raise FitError(f"{spec_path}: convention must be 'opencv' or 'opengl', got {convention!r}")
    flip = np.diag([1.0, -1.0, -1.0, 1.0]) if convention == "opencv" else np.eye(4)
    dev = torch_device(device)
    masks, normals, depths, view_m, proj_m, eyes, names = [], [], [], [], [], [], []
    images: list[np.ndarray] = []
    size = None
    near = _spec_number(spec, "near", str(spec_path), 1e-3, positive=True)
    far = _spec_number(spec, "far", str(spec_path), 1e4, positive=True)
    for i, v in enumerate(views):
        where = f"{spec_path}: views[{i}]"
        if not isinstance(v, dict):
            raise FitError(f"{where} must be an object with mask, fx, fy, cx, cy and a camera "
                           f"matrix, got {_json_kind(v)}")
        for key in ("mask", "fx", "fy", "cx", "cy"):
            if key not in v:
                raise FitError(f"{where} lacks {key!r}")
        fx, fy = (_spec_number(v, k, where, positive=True) for k in ("fx", "fy"))
        cx, cy = (_spec_number(v, k, where) for k in ("cx", "cy"))
        mask = _mask_channel(_read_float_image(_view_file(directory, v["mask"], where,
                                                          "mask")))
        if not float(mask.max()) > 0.5:
            raise FitError(f"{where}: the mask {v['mask']} has no foreground (no pixel > 0.5): "
                           "a view that does not show the subject cannot be fitted; fix the mask "
                           "(white or alpha = subject) or remove the view")
        h, w = mask.shape[:2]
        if size is None:
            size = (h, w)
        elif size != (h, w):
            raise FitError(f"{where}: every view must have the same size; {v['mask']} is "
                           f"{w}x{h}, the first is {size[1]}x{size[0]}")
        if "world_to_camera" in v:
            w2c = _spec_matrix(v["world_to_camera"], (4, 4), where, "world_to_camera")
        elif "camera_to_world" in v:
            c2w = _spec_matrix(v["camera_to_world"], (4, 4), where, "camera_to_world")
            if abs(np.linalg.det(c2w)) < 1e-12:
                raise FitError(f"{where}: 'camera_to_world' is singular")
            w2c = np.linalg.inv(c2w)
        else:
            raise FitError(f"{where} needs 'world_to_camera' or 'camera_to_world' (4x4)")
        view = flip @ w2c
        rot = view[:3, :3]
        if abs(np.linalg.det(rot) - 1.0) > 1e-3 or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-3:
            raise FitError(f"{where}: the camera matrix's rotation is not orthonormal")
        eye = -rot.T @ view[:3, 3]
        if not near < far:
            raise FitError(f"{spec_path}: need near < far, got near={near}, far={far}")
        proj = _intrinsics_projection(fx, fy, cx, cy, w, h, near, far)
        scale = resolution / max(h, w)
        hh, ww = max(1, round(h * scale)), max(1, round(w * scale))
        m = _resize(mask, hh, ww)
        masks.append(np.clip(m, 0.0, 1.0))
        if v.get("image"):
            images.append(_view_image(directory, v["image"], where, (h, w)))
        if v.get("normal"):
            n = _read_float_image(_view_file(directory, v["normal"], where, "normal"))
            if n.shape[:2] != (h, w) or n.shape[-1] < 3:
                raise FitError(f"{where}: the normal map {v['normal']} must be RGB of the "
                               f"mask's size {w}x{h}, got {n.shape[1]}x{n.shape[0]}x{n.shape[2]}")
            n = n[..., :3] * 2.0 - 1.0
            n = n @ flip[:3, :3]  # to OpenGL camera axes (flip is its own inverse)
            n = n @ rot  # camera to world: R^T n, row vectors
            # averaged over the foreground only: the map's background (often black, which
            # decodes to (-1, -1, -1)) must not bleed into the silhouette's pixels
            fg = (mask > 0.5).astype(np.float32)
            n = _resize(n * fg, hh, ww) / np.maximum(_resize(fg, hh, ww), 1e-6)
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            normals.append(n * (m > 0.5))
        if v.get("depth"):
            d = _read_float_image(_view_file(directory, v["depth"], where, "depth"))[..., :1]
            depths.append(_resize(d, hh, ww, nearest=True))
        view_m.append(view)
        proj_m.append(proj)
        eyes.append(eye)
        names.append(str(v.get("name", Path(v["mask"]).stem)))
    for kind, lst in (("a normal map", normals), ("a depth map", depths),
                      ("an image", images)):
        if lst and len(lst) != len(views):
            raise FitError(f"{spec_path}: give {kind} for every view or for none")

    def tens(a):
        return torch.as_tensor(np.stack(a), dtype=torch.float32, device=dev)

    cams = Cameras(tens(view_m), tens(proj_m), tens(eyes))
    ref = ReferenceViews(cams, tens(masks), tens(normals) if normals else None,
                         tens(depths) if depths else None)
    up, front = (None if spec.get(k) is None else _spec_matrix(spec[k], (3,), str(spec_path), k)
                 for k in ("up", "front"))
    for key, value in (("up", up), ("front", front)):
        if value is not None and np.linalg.norm(value) == 0:
            raise FitError(f"{spec_path}: {key!r} must be a non-zero direction")
    check_image_views(ref, names, str(spec_path))
    return {"views": ref, "up": up, "front": front, "names": names,
            "images": images or None}


def _views_in_frame(views: ReferenceViews, world_to_frame: Similarity) -> ReferenceViews:
    """The same views with cameras and reference data expressed in another frame (a
    similarity ``x_frame = s R x_world + t``): views rotate, positions scale, depths scale."""
    from hew.render.cameras import Cameras

    inv = world_to_frame.inverse()  # frame -> world
    dev = views.mask.device
    m = torch.as_tensor(inv.matrix, dtype=torch.float32, device=dev)
    view = views.cameras.view @ m
    view[:, :3, :] = view[:, :3, :] / float(inv.scale)  # perspective is scale invariant
    eye = torch.as_tensor(world_to_frame.apply(views.cameras.eye.cpu().numpy()),
                          dtype=torch.float32, device=dev)
    cams = Cameras(view, views.cameras.projection.clone(), eye)
    normals = None
    if views.normals is not None:
        r = torch.as_tensor(world_to_frame.rotation, dtype=torch.float32, device=dev)
        normals = views.normals @ r.T
    depth = None if views.depth is None else views.depth * float(world_to_frame.scale)
    return ReferenceViews(cams, views.mask, normals, depth)


def _with_depth_range(cameras, center: np.ndarray, radius: float):
    """The same cameras with each projection's near/far planes reset around a sphere
    (``center``, ``radius``): keeps the depth test precise whatever the file's units."""
    from hew.render.cameras import Cameras

    dist = torch.linalg.norm(cameras.eye - torch.as_tensor(center, dtype=torch.float32,
                                                           device=cameras.device), dim=-1)
    near = (dist - 2.0 * radius).clamp_min(1e-3 * dist) * 0.5
    far = (dist + 2.0 * radius) * 2.0
    proj = cameras.projection.clone()
    proj[:, 2, 2] = (far + near) / (near - far)
    proj[:, 2, 3] = 2.0 * far * near / (near - far)
    return Cameras(cameras.view, proj, cameras.eye)


def _rotation_from_axis_angle(v: torch.Tensor) -> torch.Tensor:
    theta = v.norm().clamp_min(1e-12)
    k = v / theta
    zero = torch.zeros((), dtype=v.dtype)
    kx = torch.stack([torch.stack([zero, -k[2], k[1]]), torch.stack([k[2], zero, -k[0]]),
                      torch.stack([-k[1], k[0], zero])])
    return torch.eye(3, dtype=v.dtype) + torch.sin(theta) * kx + (1 - torch.cos(theta)) * kx @ kx


# The 2D landmark term's weight in the placement's silhouette refinement (the silhouettes
# alone let a near-symmetric head roll or pitch; the landmarks hold the face's frame).
ALIGN_LANDMARK_WEIGHT = 1.0


def _landmark_placement(template, ref: ReferenceViews, lm) -> tuple[Similarity | None, dict]:
    """The template -> world similarity from MediaPipe's landmarks in the views: triangulated
    per landmark across the views (``hew.fit.image_landmarks.triangulate_landmarks``), then the
    robust similarity from the template's landmarks to those. (None, info) where fewer than 2
    views have a face or too few landmarks triangulate."""
    from hew.fit.image_landmarks import triangulate_landmarks

    info: dict = {"views_with_face": int(lm.found.sum()), "views": len(lm.found)}
    if lm.found.sum() < 2:
        return None, info
    points, inlier = triangulate_landmarks(ref.cameras, lm)
    ids = np.asarray(template.landmarks.ids)
    rows = np.flatnonzero(ids < len(points))
    rows = rows[np.isfinite(points[ids[rows], 0])]
    info.update({"views_agreeing": int(inlier.any(1).sum()), "triangulated": int(len(rows))})
    if len(rows) < 6:
        return None, info
    src = template.landmark_positions()[rows]
    t, keep = robust_umeyama(src, points[ids[rows]])
    r = np.linalg.norm(t.apply(src[keep]) - points[ids[rows]][keep], axis=1)
    info.update({"pairs_kept": int(keep.sum()),
                 "residual_median_relative": float(np.median(r)) / (
                     t.scale * float(np.ptp(template.vertices[:, 1])))})
    return t, info


def _mask_placement(template, ref: ReferenceViews, target: dict) -> Similarity:
    """The template -> world similarity from the masks (see the module notes) and the up/front
    hints: the fallback where the images show no face."""
    cams = ref.cameras
    h, w = ref.resolution
    # Translation: the point closest to the rays through the mask centroids.
    center, _ = _nearest_point(*_mask_centroid_rays(ref))
    extents = []
    for k in range(len(ref)):
        rows = np.flatnonzero(ref.mask[k, ..., 0].cpu().numpy().max(1) > 0.5)
        if len(rows):
            extents.append((k, (rows.max() - rows.min() + 1) / h))
    # Scale: the mask height at the centre's distance, against the template's height.
    heights = []
    for k, frac in extents:
        dist = float(np.linalg.norm(cams.eye[k].cpu().numpy() - center))
        p11 = float(cams.projection[k, 1, 1])
        heights.append(frac * 2.0 * dist / p11)
    tv = template.vertices
    t_height = float(tv[:, 1].max() - tv[:, 1].min())
    scale = float(np.median(heights)) / t_height if heights else 1.0
    # Rotation: template +y to the world's up, +z (the face) to the front.
    up = target.get("up")
    up = np.array([0.0, 1.0, 0.0]) if up is None else up / np.linalg.norm(up)
    front = target.get("front")
    if front is None:
        front = cams.eye[0].cpu().double().numpy() - center
    front = front - up * (front @ up)
    if np.linalg.norm(front) < 1e-9:
        front = np.cross(up, [1.0, 0.0, 0.0])
    front /= np.linalg.norm(front)
    rot0 = np.stack([np.cross(up, front), up, front], axis=1)  # columns: x, y, z images
    t_center = 0.5 * (tv.min(0) + tv.max(0))
    return Similarity(scale, rot0, center - scale * rot0 @ t_center)


def align_to_images(template, target: dict, steps: int = 150, progress: bool = True,
                    views_per_step: int = 4, seed: int = 0) -> tuple[Similarity, dict]:
    """Place the template in the cameras' world: the similarity template -> world that makes
    its silhouettes match the masks (see the module notes). With ``target["landmarks"]`` (a
    ``hew.fit.image_landmarks.ViewLandmarks``) the start is the landmark placement, and the
    refinement keeps the landmarks on the detected ones; where fewer than 2 views have a face
    it warns and starts from the masks and up/front. Each refinement step renders
    ``views_per_step`` views (a seeded random choice; the landmark term sees all of them).
    Returns ``(transform, info)``."""

    from hew.fit.image_landmarks import ImageLandmarkTerm

    ref: ReferenceViews = target["views"]
    h, w = ref.resolution
    lm = target.get("landmarks")
    init, info = None, {"method": "silhouettes"}
    if lm is not None:
        init, info["landmarks"] = _landmark_placement(template, ref, lm)
        if init is None:
            warnings.warn(f"a face was found in {int(lm.found.sum())} of the {len(lm.found)} "
                          "views' images (2 are needed to triangulate its landmarks): placing "
                          "the head from the masks and cameras.json's up/front instead, which "
                          "can turn it upside down or backwards; check preview.png", stacklevel=2)
        else:
            info["method"] = "landmarks+silhouettes"
    if init is None:
        init = _mask_placement(template, ref, target)
    tv = template.vertices
    t_center = 0.5 * (tv.min(0) + tv.max(0))
    center = init.apply(t_center[None])[0]
    scale = init.scale
    cams = _with_depth_range(ref.cameras, center,
                             scale * float(np.linalg.norm(tv.max(0) - tv.min(0))))
    term = None
    if info["method"] == "landmarks+silhouettes":
        term = ImageLandmarkTerm(template, cams, lm, device=ref.mask.device)

    # Silhouette refinement of log-scale, axis-angle and translation.
    dev = ref.mask.device
    verts0 = torch.as_tensor(tv - t_center, dtype=torch.float32)
    faces = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
    from hew.render.ops import edge_wings

    wings = edge_wings(faces)
    log_s = torch.tensor(math.log(scale), requires_grad=True)
    aa = torch.full((3,), 1e-6, requires_grad=True)
    trans = torch.tensor(center, dtype=torch.float32, requires_grad=True)
    base = torch.as_tensor(init.rotation, dtype=torch.float32)
    size = scale * float(tv[:, 1].max() - tv[:, 1].min())
    opt = torch.optim.Adam([{"params": [log_s], "lr": 0.01}, {"params": [aa], "lr": 0.01},
                            {"params": [trans], "lr": 0.01 * size}])
    bar = _progress(steps, progress, "align")
    loss_value = lmk_value = math.nan
    gen = torch.Generator().manual_seed(seed)
    batch = min(max(int(views_per_step), 1), len(ref))
    for _ in range(steps):
        opt.zero_grad()
        rot = _rotation_from_axis_angle(aa) @ base
        v = (torch.exp(log_s) * verts0 @ rot.T + trans).to(dev)
        index = torch.randperm(len(ref), generator=gen)[:batch].to(dev)
        out = L.render_geometry(v, faces, cams[index], (h, w), wings=wings)
        loss = L.silhouette_loss(out["mask"], ref.mask[index])
        loss_value = float(loss.detach())
        if term is not None:
            lmk = ALIGN_LANDMARK_WEIGHT * term(v)
            lmk_value = float(lmk.detach())
            loss = loss + lmk
        loss.backward()
        opt.step()
        if bar is not None:
            bar.set_postfix_str(f"silhouette={loss_value:.4g}", refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    with torch.no_grad():
        rot = (_rotation_from_axis_angle(aa) @ base).double().numpy()
        s = float(torch.exp(log_s))
        t = trans.double().numpy() - s * rot @ t_center
    info.update({"initial": init.to_json(), "silhouette": loss_value})
    if term is not None:
        info["landmark_2d"] = lmk_value
    return Similarity(s, rot, t), info


def detect_image_target_landmarks(target: dict) -> tuple[object | None, dict]:
    """MediaPipe's landmarks in an image target's images (``load_image_target``'s dict) on the
    fit's grid: (``hew.fit.image_landmarks.ViewLandmarks`` or None, info). None, with a warning,
    where the views have no images or MediaPipe is not installed."""

    from hew import landmarks as LM
    from hew.fit.image_landmarks import detect_view_landmarks

    start = time.perf_counter()
    if not target.get("images"):
        warnings.warn("cameras.json names no 'image' per view: no face landmarks to place the "
                      "head by; placing it from the masks and up/front, which can turn it upside "
                      "down or backwards (add the photographs or renders, README.md 'Fitting "
                      "from images')", stacklevel=2)
        return None, {"found": False, "reason": "no images"}
    try:
        ref = target["views"]
        lm = detect_view_landmarks(target["images"], ref.resolution,
                                   ref.mask[..., 0].cpu().numpy())
    except LM.LandmarksUnavailable as exc:
        warnings.warn(f"{exc}. Placing the head from the masks and up/front instead",
                      stacklevel=2)
        return None, {"found": False, "reason": str(exc)}
    return lm, {"found": bool(lm.found.any()), "views_with_face": int(lm.found.sum()),
                "seconds": round(time.perf_counter() - start, 3)}


def fit_images(template, directory: str | Path, config: FitConfig | None = None, *,
               progress: bool = True, align_steps: int = 150) -> FitResult:
    """Fit ``template`` to posed images with masks (README.md, "Fitting from images"). The
    result's ``alignment`` maps the cameras' world into the template frame. With images in the
    views and ``config.detect_landmarks``, MediaPipe's landmarks place the head and pull the
    template's landmarks in 2D (``config.regularizers.landmark_2d``); the result's ``metrics``
    hold their reprojection error (``metrics.json``: ``landmark_reprojection``)."""
    from hew.fit.image_landmarks import ImageLandmarkTerm, reprojection_error

    cfg = config or FitConfig()
    if cfg.reference.chamfer > 0:
        raise FitError("the chamfer term needs a target mesh; set reference.chamfer to 0 for "
                       "image targets")
    target = load_image_target(directory, cfg.resolution, cfg.device)
    lm, detection = None, None
    if cfg.detect_landmarks and template.landmarks is not None:
        lm, detection = detect_image_target_landmarks(target)
    target["landmarks"] = lm
    template_to_world, info = align_to_images(template, target, align_steps, progress,
                                              cfg.views_per_step, cfg.seed)
    if detection is not None:
        info["landmark_detection"] = detection
    world_to_template = template_to_world.inverse()
    views = _views_in_frame(target["views"], world_to_template)
    tv = template.vertices
    views.cameras = _with_depth_range(views.cameras, 0.5 * (tv.min(0) + tv.max(0)),
                                      float(np.linalg.norm(tv.max(0) - tv.min(0))))
    placed = lm is not None and lm.inlier is not None and bool(lm.inlier.any())
    vertex_loss = None
    if placed and cfg.regularizers.landmark_2d > 0:
        term = ImageLandmarkTerm(template, views.cameras, lm, device=views.mask.device)

        def vertex_loss(step: int, verts: torch.Tensor) -> torch.Tensor:
            return cfg.regularizers.landmark_2d * term(verts)

    result = fit_views(template, views, cfg, progress=progress, vertex_loss=vertex_loss)
    result.alignment, result.alignment_info = world_to_template, info
    if placed:
        rep = reprojection_error(template, result.vertices, views.cameras, lm, target["names"])
        before = reprojection_error(template, tv, views.cameras, lm)
        rep["template_error_median"] = before.get("error_median")
        result.metrics["landmark_reprojection"] = rep
    return result
