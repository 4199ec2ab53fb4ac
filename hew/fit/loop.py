"""Reference-guided fitting: wrap a template (rig, UVs, blendshapes, landmarks kept) onto a
target mesh of any topology, scale and placement, or onto posed images with masks.

Pipeline:

1. **Similarity alignment** (scale, rotation, translation) of the target into the template's
   frame, :func:`align_similarity`:

   - with target landmarks (MediaPipe ids matching the template's, at least 3; given, or
     detected on the target by ``hew.landmarks.detect_mesh``): the closed-form least-squares
     similarity of the landmark pairs (Umeyama 1991), refitted without the pairs beyond 3x the
     median residual (:func:`robust_umeyama`), then ICP;
   - otherwise (no face found: a warning): moment initialisation (centroids, the ratio of RMS
     radii for the scale) with 48 rotation candidates (the 24 proper rotations between the two
     principal-axis frames, to cover the sign and order ambiguity of PCA, and the 24 axis-aligned
     rotations, for files saved z-up or facing another axis), each refined by a few iterations of
     ICP; the lowest untrimmed symmetric mean distance wins (the trimmed residual cannot tell
     near-symmetric flips apart) and is refined to convergence. The ICP is symmetric (closest
     points both ways, pairs beyond 2.5x the median distance dropped) with a similarity Umeyama
     step per iteration; the last stage is point-to-plane Gauss-Newton on exact closest points
     (point-to-point converges only linearly and stalls where the surfaces slide).
   - image targets: :func:`align_to_images` places the template in the cameras' world by
     triangulating the mask centroids (translation), the mask extents (scale) and the up/front
     hints (rotation), then refines scale, rotation and translation on the silhouettes by
     gradient descent through the rasterizer.

2. **Deformation** (:func:`fit_views`): Adam on the Jacobians J (lr 0.01), the per-face scales W
   (lr 0.015) and the component centroids, against reference views at cameras sampled around
   the head (renders of the aligned target, or the posed images): antialiased silhouettes,
   normal images and optionally depth (``hew.objectives.multiview_loss``), plus the regularizers of
   ``hew.objectives`` (landmarks, evolving contour, symmetry) and an optional 3D chamfer term.

3. **Outputs** (:func:`write_fit_outputs`): ``avatar.obj`` / ``.mtl`` / ``albedo.png``,
   ``avatar.glb`` with blendshapes carried over by deformation transfer and the skin joints
   moved with the surface, ``landmarks.json``, ``parts.json``, ``alignment.json``,
   ``metrics.json``, ``config.yaml``, ``preview.png`` and ``turntable.gif``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hew import objectives as L
from hew.components import (
    FLAT_KEYS,
    DeformationConfig,
    FitCameraConfig,
    FitRegularizerConfig,
    ReferenceTermsConfig,
)
from hew.device import torch_device, warp_alias
from hew.fit.align import (
    DEFAULT_LANDMARK_WEIGHT,
    FitError,
    Similarity,
    _landmark_pairs,
    align_similarity,
    check_target_mesh,
    detect_target_landmarks,
    second_reading,
)
from hew.fit.image_landmarks import DEFAULT_IMAGE_LANDMARK_WEIGHT
from hew.run.outputs import (
    format_terms,
    progress_bar,
)
from hew.run.settings import build_settings, check_on_init, nest_keys, setting, settings_dict

__all__ = [
    "FitConfig",
    "FitResult",
    "ReferenceViews",
    "head_cameras",
    "render_reference_views",
    "fit_views",
    "fit_step_iteration",
    "fit_mesh",
]


# --------------------------------------------------------------------------------------------
# Reference views


@dataclass
class ReferenceViews:
    """Reference images at known cameras, in the template's frame.

    cameras: ``hew.render.cameras.Cameras`` [K]; mask [K, H, W, 1] in [0, 1]; normals [K, H, W, 3]
    unit world normals (zero outside) or None; depth [K, H, W, 1] distance along the viewing
    axis or None."""

    cameras: object
    mask: torch.Tensor
    normals: torch.Tensor | None = None
    depth: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.mask.shape[0]

    @property
    def resolution(self) -> tuple[int, int]:
        return int(self.mask.shape[1]), int(self.mask.shape[2])

    def select(self, index: torch.Tensor) -> tuple[object, dict]:
        idx = index.to(self.mask.device)
        cams = self.cameras[idx]
        ref = {"mask": self.mask[idx],
               "normals": None if self.normals is None else self.normals[idx],
               "depth": None if self.depth is None else self.depth[idx]}
        return cams, ref


def head_cameras(vertices: np.ndarray, count: int, rng: np.random.Generator | int | None = 0,
                 elevation_range: tuple[float, float] = (-15.0, 40.0),
                 azimuth_range: tuple[float, float] = (-180.0, 180.0), fov: float = 30.0,
                 device=None):
    """``count`` orbit cameras around a head [V, 3] (template frame: +y up, face along +z):
    azimuths stratified over ``azimuth_range`` (jittered), elevations uniform in sin over the
    range, radius so the bounding sphere fills about 90 % of the field of view."""
    from hew.render.cameras import orbit_cameras

    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    center = 0.5 * (lo + hi)
    radius_bound = 0.5 * float(np.linalg.norm(hi - lo))
    dist = radius_bound / math.sin(math.radians(fov) * 0.5) * 1.05
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    a0, a1 = azimuth_range
    az = a0 + (a1 - a0) * (np.arange(count) + gen.random(count)) / count
    s0, s1 = np.sin(np.deg2rad(elevation_range))
    el = np.rad2deg(np.arcsin(gen.uniform(s0, s1, count)))
    return orbit_cameras(az, el, dist, fov, center.astype(np.float32),
                         near=max(dist - 2 * radius_bound, 1e-3 * dist) * 0.5,
                         far=(dist + 2 * radius_bound) * 2.0, device=device)


@torch.no_grad()
def render_reference_views(vertices: np.ndarray, faces: np.ndarray, cameras, resolution: int,
                           depth: bool = False, batch: int = 8) -> ReferenceViews:
    """Render a target mesh (any topology) at ``cameras``: masks, world normals (and depth)."""
    from hew import render

    dev = cameras.device
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32, device=dev)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int32, device=dev)
    wings = render.edge_wings(f)
    masks, normals, depths = [], [], []
    for start in range(0, len(cameras), batch):
        cams = cameras[start:start + batch]
        out = L.render_geometry(v, f, cams, resolution, wings=wings, depth=depth)
        masks.append(out["mask"])
        # A scan's winding may be inconsistent: orient normals towards the camera.
        n = out["normals"]
        origins, dirs = cams.pixel_rays(*out["mask"].shape[1:3])
        facing = (n * dirs).sum(-1, keepdim=True)
        normals.append(torch.where(facing > 0, -n, n))
        if depth:
            depths.append(out["depth"])
    return ReferenceViews(cameras, torch.cat(masks), torch.cat(normals),
                          torch.cat(depths) if depth else None)


# --------------------------------------------------------------------------------------------
# The fit


def _fit_deformation() -> DeformationConfig:
    # A fit's gradients are consistent: a few hundred steps at 0.003 / 0.005 converge without
    # crumpling the closed lips and cavities (the paper's 0.01 self-intersects there).
    return DeformationConfig(mode="jw", lr_j=0.003, lr_w=0.005, lr_centroid=0.005,
                             lr_offsets=0.001, symmetrize=False)


def _fit_cameras() -> FitCameraConfig:
    return FitCameraConfig(azimuth_range=(-180.0, 180.0), elevation_range=(-15.0, 40.0),
                           fov=30.0)


def _fit_regularizers() -> FitRegularizerConfig:
    return FitRegularizerConfig(landmark=None, contour=0.0, contour_refresh=300, symmetry=0.0,
                                penetration=1.0, landmark_2d=DEFAULT_IMAGE_LANDMARK_WEIGHT)


@dataclass
class FitConfig:
    """Options of a fit (all have working defaults; ``hew fit --help`` lists them too).

    Components (``hew.components``): ``deformation`` (mode, lr_j, lr_w, lr_centroid,
    lr_offsets, symmetrize; a fit's learning rates 0.003 / 0.005: the paper's 0.01 / 0.015 suit
    20,000 noisy SDS steps, a fit's gradients are consistent and a few hundred steps at the
    lower rates converge without crumpling the closed lips and cavities), ``cameras`` (the
    pool's azimuth / elevation ranges and fov), ``regularizers`` (landmark: L_lmk against the
    target's landmarks when it has them, else the template's; None: ``DEFAULT_LANDMARK_WEIGHT``
    with target landmarks, detected or given, and 0 without; contour, contour_refresh,
    symmetry, penetration, landmark_2d), ``reference`` (silhouette, normal, depth, chamfer,
    chamfer_samples).

    steps: optimisation steps; views_per_step: cameras per step; views: size of the pool of
    reference views rendered from a mesh target; resolution: render size; decay_start: the
    fraction of the steps after which the learning rates decay. detect_landmarks: a mesh target
    without given landmarks gets MediaPipe's (``hew.landmarks.detect_mesh``) for the alignment
    and L_lmk; an image target's images are detected (``hew.fit.image_landmarks``) for the
    placement and the 2D landmark term, weighted by regularizers.landmark_2d (mean squared pixel
    distance over the target's interocular distance squared).

    ``from_dict`` reads the nested form (``{"deformation": {"lr_j": 0.02}}``), dotted keys
    (``deformation.lr_j``) and the flat names of earlier configs (``lr_j``).
    """

    steps: int = setting(300, check=("positive",))
    views_per_step: int = setting(4, check=("positive",))
    views: int = setting(48, check=("positive",))
    resolution: int = setting(128, check=("positive",))
    deformation: DeformationConfig = field(default_factory=_fit_deformation)
    cameras: FitCameraConfig = field(default_factory=_fit_cameras)
    regularizers: FitRegularizerConfig = field(default_factory=_fit_regularizers)
    reference: ReferenceTermsConfig = field(default_factory=ReferenceTermsConfig)
    decay_start: float = setting(0.7, check=("unit_interval",))
    seed: int = 0
    device: str | None = None
    detect_landmarks: bool = True

    def __post_init__(self):
        check_on_init(self, FitError)

    def to_json(self) -> dict:
        """The settings as plain nested data (config.yaml)."""
        return settings_dict(self)

    to_dict = to_json

    @classmethod
    def from_dict(cls, data: dict, where: str = "") -> FitConfig:
        """A FitConfig from a mapping: nested, dotted or the flat names of earlier configs
        (``hew.components.FLAT_KEYS``); a key that names no setting is refused with the list
        of valid keys (``where``, e.g. the file, leads the message)."""
        return build_settings(cls, nest_keys(cls, data, FitError, FLAT_KEYS, where), FitError)

    def landmark_weight(self, target_landmarks: bool) -> float:
        """L_lmk's weight: ``regularizers.landmark`` when set, else the default for a target
        with (or without) landmarks."""
        if self.regularizers.landmark is not None:
            return float(self.regularizers.landmark)
        return DEFAULT_LANDMARK_WEIGHT if target_landmarks else 0.0


@dataclass
class FitResult:
    """vertices [V, 3] of the fitted avatar (template frame); state: its ``DeformState``;
    history: per-step loss terms; alignment: target -> template similarity (None when the
    target was given in the template frame); seconds: wall time of the optimisation."""

    vertices: np.ndarray
    state: object
    history: list[dict]
    alignment: Similarity | None = None
    alignment_info: dict = field(default_factory=dict)
    seconds: float = 0.0
    reference: ReferenceViews | None = None
    metrics: dict = field(default_factory=dict)  # merged into metrics.json (image targets)


def fit_views(
    template,
    reference: ReferenceViews,
    config: FitConfig | None = None,
    *,
    target_landmarks: np.ndarray | None = None,
    landmark_rows: np.ndarray | None = None,
    landmark_weights: np.ndarray | None = None,
    target_points: np.ndarray | None = None,
    model=None,
    gradient_hook: Callable[[int, dict], None] | None = None,
    extra_loss: Callable[[int, dict, object], torch.Tensor] | None = None,
    vertex_loss: Callable[[int, torch.Tensor], torch.Tensor] | None = None,
    progress: bool = True,
) -> FitResult:
    """Deform ``template`` (a ``HeadTemplate``) to match ``reference`` views (template frame).

    target_landmarks [L, 3] with landmark_rows [L] (rows of ``template.landmarks``): L_lmk pulls
    those landmarks onto the target's; without them the landmark term (if weighted) holds the
    template's landmarks. landmark_weights [L]: each landmark's weight in L_lmk's mean (default
    equal; a detection's, :func:`landmark_spread_weights`). target_points [N, 3]: surface
    samples of the target for the chamfer term. gradient_hook(step, parameters) runs after
    backward and before the optimiser step (the ablation adds noise there).
    extra_loss(step, rendered, cameras) adds a term computed from this step's render
    (``hew.objectives.render_geometry``'s dict; ``bench/ablation.py`` adds SDS-like image-space
    noise through it). vertex_loss(step, vertices) adds a term of this step's vertices (an image
    target's 2D landmarks). Returns a FitResult."""
    from hew.iteration import IterationError

    cfg = config or FitConfig()
    it = fit_step_iteration(template, reference, cfg, model=model,
                            target_landmarks=target_landmarks, landmark_rows=landmark_rows,
                            landmark_weights=landmark_weights, target_points=target_points,
                            gradient_hook=gradient_hook, extra_loss=extra_loss,
                            vertex_loss=vertex_loss)
    history: list[dict] = []
    bar = _progress(cfg.steps, progress, "fit")
    start = time.perf_counter()
    for _ in range(cfg.steps):
        try:
            terms = it.step()
        except IterationError as exc:  # the non-finite loss: the fit's own error type
            raise FitError(str(exc)) from exc
        record = {name: float(v) for name, v in terms.items()}
        history.append(record)
        if bar is not None:
            bar.set_postfix_str(_fmt(record), refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - start
    final = it.current_vertices().double().cpu().numpy()
    return FitResult(final, it.state, history, seconds=seconds, reference=reference)


def fit_step_iteration(template, reference: ReferenceViews, config: FitConfig, *,
                       model=None, **terms):
    """The ``hew.iteration.GeometryIteration`` whose steps ``fit_views`` runs (and ``hew bench``
    times): ``hew.iteration.fit_iteration`` on ``model`` (default: the template's, float32, on
    the reference's device) with ``make_solver``'s solver. On CUDA the dense-inverse refinement
    runs one step per solve with no read-back (float32 rounding, as generate does), so the
    engine part is captured as CUDA graphs here; the CPU (Cholesky) runs the same code
    eagerly. ``terms``: ``fit_iteration``'s target_landmarks, landmark_rows, landmark_weights,
    target_points, gradient_hook, extra_loss, vertex_loss."""
    from hew.geometry.model import DeformModel
    from hew.geometry.solvers import make_solver, use_one_refinement_step
    from hew.iteration import fit_iteration

    if model is None:
        model = DeformModel(template.vertices, template.faces,
                            device=_wp_alias(reference.mask.device), dtype="float32")
    solver = make_solver(model)
    use_one_refinement_step(solver)
    it = fit_iteration(template, reference, config, model=model, solver=solver, **terms)
    if it.capturable:
        it.capture()
    return it


# fit_views' name for hew.device.warp_alias (the one torch -> Warp device-name mapping).
_wp_alias = warp_alias


def _fmt(terms: dict) -> str:
    return format_terms(terms)


def _progress(total: int, enabled: bool, desc: str):
    return progress_bar(total, enabled, desc)


def _target_landmarks(template, tv: np.ndarray, tf: np.ndarray, cfg: FitConfig,
                      target_landmarks: dict | None) -> tuple[dict | None, dict | None]:
    """(target landmarks, the detection's info): those given, else detected with
    ``cfg.detect_landmarks`` (info None when nothing was detected)."""
    if target_landmarks is None and cfg.detect_landmarks and template.landmarks is not None:
        return detect_target_landmarks(tv, tf)
    return target_landmarks, None


def align_target_mesh(template, target_vertices: np.ndarray, target_faces: np.ndarray,
                      config: FitConfig | None = None, *, target_landmarks: dict | None = None,
                      align: bool = True, detection: dict | None = None):
    """The first stage of :func:`fit_mesh`: the target's landmarks (given, or detected with
    ``config.detect_landmarks``) and the similarity mapping the target [V, 3] / [F, 3] into the
    template's frame. ``detection``: the info of the detection that gave ``target_landmarks``.
    Returns ``(alignment, info, rows, target_positions, detection)``: rows
    into ``template.landmarks`` and the paired target landmarks [L, 3] (target frame; both
    None without landmarks), and the detection's info (None when nothing was detected)."""
    cfg = config or FitConfig()
    tv, tf = check_target_mesh(target_vertices, target_faces)
    if detection is None:
        target_landmarks, detection = _target_landmarks(template, tv, tf, cfg, target_landmarks)
    rows, lm_target = _landmark_pairs(template, target_landmarks)
    alignment, info = Similarity(), {"method": "none"}
    if align:
        lm_template = None if rows is None else template.landmark_positions()[rows]
        alignment, info = align_similarity(template.vertices, template.faces, tv, tf,
                                           template_landmarks=lm_template,
                                           target_landmarks=lm_target, rng=cfg.seed,
                                           surface_refine=doubtful_detection(detection),
                                           mirror_center=_mirror_center(template))
        if detection is not None and not detection.get("unavailable") and (
                not detection["found"] or doubtful_detection(detection)):
            # a doubtful reading (or none) may leave the face elsewhere than in front: checked,
            # and read again from where the face shows (confident readings skip the check)
            alignment, info, rows, lm_target, detection = second_reading(
                template, tv, tf, alignment, info, rows, lm_target, detection, rng=cfg.seed,
                mirror_center=_mirror_center(template), doubtful=doubtful_detection)
    if detection is not None:
        info["landmark_detection"] = detection
    return alignment, info, rows, lm_target, detection



def doubtful_detection(detection: dict | None) -> bool:
    """Whether a target's detected landmarks (``detect_target_landmarks``' info) were read
    with doubt, so that ``align_similarity`` refines their similarity by the surfaces: no view
    reached the detector's confidence, or the face frame's reading disagrees with the surface
    (MediaPipe's depth against the mesh's; the ogre sculpt in every pose, read at 0.6-0.8, its
    landmark similarities 6-21 degrees apart across poses; never the scans, read at 0.8-0.9)."""
    if not detection or not detection.get("found"):
        return False
    return bool(detection.get("low_confidence") or not detection.get("depth_agreement", True))


def _mirror_center(template) -> float | None:
    """The template's mirror plane x = c (None without a mirror map)."""
    from hew.templates.base import mirror_plane

    return None if template.mirror is None else mirror_plane(template.vertices, template.mirror)


def symmetric_landmark_targets(template, rows: np.ndarray, aligned: np.ndarray,
                               target_vertices: np.ndarray, target_faces: np.ndarray
                               ) -> tuple[np.ndarray, dict]:
    """The detected target landmarks (``rows`` [L] into ``template.landmarks``, positions
    [L, 3] on the aligned target ``target_vertices`` / ``target_faces``) averaged with their
    mirror partners' reflections where the target's face is symmetric
    (``hew.landmarks.symmetrize_landmarks``; the partners from the template's own table about
    its mirror plane). Unchanged, with the reason, for a template without a mirror map.
    Returns (positions [L, 3], info)."""
    from hew.landmarks.mesh import mirror_partners, symmetrize_landmarks

    center = _mirror_center(template)
    if center is None:
        return aligned, {"symmetrized": False, "why": "the template has no mirror map"}
    surface = template.landmarks.ids < 468  # the pupils are no surface points
    partners = mirror_partners(template.landmarks.ids[surface],
                               template.landmark_positions()[surface], center)
    return symmetrize_landmarks(template.landmarks.ids[rows], aligned, partners,
                                target_vertices, target_faces)


def _reading_cache_dir() -> Path:
    """Where template readings are cached: ``readings`` beside the built templates
    (``hew.templates.makehuman.cache_dir``)."""
    from hew.templates.makehuman import cache_dir

    return cache_dir() / "readings"


def _reading_key(template, symmetrize: bool) -> str:
    """What a template's reading depends on: its surface and table, the symmetrisation, the
    detection's code (this module, ``hew.fit.align``, ``hew.landmarks``) and MediaPipe's
    version, so that a change to any of them reads the template again."""
    import hashlib
    import importlib.metadata
    import sys

    import hew.fit.align
    import hew.landmarks.detect
    import hew.landmarks.mesh

    h = hashlib.sha256(f"symmetrize={bool(symmetrize)}".encode())
    lm = template.landmarks
    for a in (template.vertices, template.faces, lm.ids, lm.faces, lm.barycentric):
        h.update(np.ascontiguousarray(a).tobytes())
    for module in (sys.modules[__name__], hew.fit.align, hew.landmarks.detect,
                   hew.landmarks.mesh):
        h.update(Path(module.__file__).read_bytes())
    try:
        h.update(importlib.metadata.version("mediapipe").encode())
    except importlib.metadata.PackageNotFoundError:
        h.update(b"no mediapipe")
    return h.hexdigest()[:32]


def template_reading(template, symmetrize: bool = True) -> tuple[dict | None, dict]:
    """The detector's reading of the template itself, made as a target's is
    (``hew.fit.align.read_mesh_landmarks``: the sweep finds the template's face as it found
    the target's, then :func:`symmetric_landmark_targets` with ``symmetrize``), cached in
    ``_reading_cache_dir()`` by what it depends on (``_reading_key``). Returns
    ({"ids", "positions"} template frame, info, "cached" saying whether it was read from the
    cache), or (None, info with the reason) where MediaPipe reads no face there or is not
    installed."""
    import json
    import os
    import tempfile
    import zipfile

    from hew import landmarks as LM
    from hew.fit.align import read_mesh_landmarks

    start = time.perf_counter()
    path = _reading_cache_dir() / f"{_reading_key(template, symmetrize)}.npz"
    try:
        with np.load(path) as data:
            info = {**json.loads(str(data["info"])), "cached": True,
                    "seconds": round(time.perf_counter() - start, 3)}
            return {"ids": data["ids"], "positions": data["positions"]}, info
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        pass  # not read yet, or a damaged file: read again
    try:
        reading, info = read_mesh_landmarks(template.vertices, template.faces,
                                            what=f"template {template.name!r}")
    except (LM.NoFaceFound, LM.LandmarksUnavailable) as exc:
        return None, {"found": False, "reason": str(exc)}
    rows, positions = _landmark_pairs(template, reading)
    if symmetrize:
        positions, info["landmark_symmetry"] = symmetric_landmark_targets(
            template, rows, positions, template.vertices, template.faces)
    ids = template.landmarks.ids[rows]
    info["seconds"] = round(time.perf_counter() - start, 3)
    try:  # written whole, then renamed: a parallel fit never reads half a file
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, ids=ids, positions=positions, info=json.dumps(info))
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache: read the template again next time
    return {"ids": ids, "positions": positions}, {**info, "cached": False}


def calibrated_landmark_targets(template, rows: np.ndarray, aligned: np.ndarray,
                                reading: dict, target_vertices: np.ndarray,
                                target_faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The detected target landmarks (``rows`` [L] into ``template.landmarks``, positions
    [L, 3] on the target ``target_vertices`` [V, 3] / ``target_faces`` [F, 3], all in the
    template's frame) moved by what the same detector gets wrong on the template itself:
    ``aligned + (table - reading)`` per landmark, ``reading`` the template's
    (:func:`template_reading`), snapped back onto the target's surface (the offset is a
    surface displacement on the template; on another head's curvature it would leave the
    surface, and L_lmk would pull against the silhouettes). The detector places a landmark by
    its own convention, which differs from the table's (hand-placed, snapped onto rims, or
    read by an earlier detection), and the pipeline adds its own offsets (lifting, fusion);
    L_lmk then compares like with like. Landmarks the template's reading lacks are left out.
    Returns (rows, positions)."""
    from hew.mesh.query import closest_points

    at = {int(i): p for i, p in zip(reading["ids"], reading["positions"], strict=True)}
    ids = template.landmarks.ids[rows]
    keep = np.array([int(i) in at for i in ids], dtype=bool)
    table = template.landmark_positions()[rows[keep]]
    read = np.array([at[int(i)] for i in ids[keep]]).reshape(-1, 3)
    _, _, moved = closest_points(aligned[keep] + table - read, target_vertices, target_faces)
    return rows[keep], moved


def landmark_spread_weights(spread: np.ndarray, interocular: float) -> np.ndarray:
    """L_lmk's weight of each detected landmark [L] from its fused views' spread [L] (RMS
    scatter about the fused point, mesh units; NaN where one view placed it): the inverse of
    its variance, ``1 / (spread² + floor²)``. The floor is the fusion's rejection radius
    (``hew.landmarks.mesh.FUSION_FLOOR`` x ``interocular``): the fusion keeps observations
    that close to the median whatever their scatter, so smaller spreads are not told apart;
    an unknown spread counts as the largest known one. Scaled to mean 1, so L_lmk's weight
    keeps its meaning; a landmark the views disagree on pulls less."""
    from hew.landmarks.mesh import FUSION_FLOOR

    s = np.asarray(spread, np.float64)
    if s.ndim != 1 or len(s) == 0 or not interocular > 0:
        raise FitError(f"landmark_spread_weights needs a spread per landmark [L] and a positive "
                       f"interocular distance, got shape {s.shape} and {interocular}")
    known = np.isfinite(s)
    s = np.where(known, s, s[known].max() if known.any() else 0.0)
    w = 1.0 / (s * s + (FUSION_FLOOR * interocular) ** 2)
    return w / w.mean()


# L_lmk leaves out the detected landmarks farther from the aligned template's than this many
# times the median distance: 3 for a confident reading (on `hew demo` 2 gave a landmark error
# of 0.90 against 0.92 % of the head height, but chamfer 0.265 against 0.229 %), 2 for a
# doubtful one, whose misread landmarks lie far enough off to fold the surface after them (the
# ogre sculpt's pose 1: two brow landmarks 26 % of the head height off, under 3x its 9.5 %
# median; its fits' self-intersection at poses 0-3, 0.12 / 2.19 / 0 / 0.08 % at 3x, 0.12 /
# 0.86 / 0 / 0 % at 2x; docs/benchmarks.md)
LANDMARK_RESIDUAL_GATE = 3.0
DOUBTFUL_LANDMARK_RESIDUAL_GATE = 2.0


def detected_landmark_targets(template, rows: np.ndarray, aligned: np.ndarray,
                              gate: float = LANDMARK_RESIDUAL_GATE
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Which detected target landmarks L_lmk pulls towards: ``rows`` [L] into
    ``template.landmarks`` and the target's landmarks [L, 3] in the template's frame ->
    the subset kept. Left out: the eye and inner-lip contours (``OPENING_CONTOURS``: a
    detection lifts them into the socket or mouth behind the rim, the table has them on the
    rim), and the pairs the alignment disagrees with (beyond ``gate`` times the median
    distance: a detection can misplace a few, and the template's and the target's faces
    differ; :func:`fit_mesh` gives ``DOUBTFUL_LANDMARK_RESIDUAL_GATE`` for a doubtful
    reading)."""
    from hew.landmarks.detect import OPENING_CONTOURS

    ids = template.landmarks.ids[rows]
    keep = ~np.isin(ids, list(OPENING_CONTOURS))
    r = np.linalg.norm(aligned - template.landmark_positions()[rows], axis=1)
    keep &= r <= gate * np.median(r[keep])
    return rows[keep], aligned[keep]



def fit_mesh(
    template,
    target_vertices: np.ndarray,
    target_faces: np.ndarray,
    config: FitConfig | None = None,
    *,
    target_landmarks: dict | None = None,
    align: bool = True,
    progress: bool = True,
    gradient_hook: Callable[[int, dict], None] | None = None,
    symmetrize_detected: bool = True,
    calibrate_detected: bool = True,
    weigh_detected: bool = False,
) -> FitResult:
    """Fit ``template`` to a target mesh of any topology, scale and placement.

    target_landmarks: optional {"ids": [L] MediaPipe ids, "positions": [L, 3] in the target's
    frame} (used for the alignment and as L_lmk's reference); without them, and with
    ``config.detect_landmarks``, MediaPipe's are detected on the target
    (:func:`detect_target_landmarks`; moments + ICP with a warning where no face is found).
    align=False takes the target as already in the template's frame. symmetrize_detected:
    detected landmarks are averaged with their mirror partners where the target's face is
    symmetric (:func:`symmetric_landmark_targets`) before L_lmk pulls towards them.
    calibrate_detected: detected landmarks read with confidence (not
    :func:`doubtful_detection`) are moved by the detector's own error on the template
    (:func:`calibrated_landmark_targets`; the template's reading costs one more detection).
    weigh_detected: each detected landmark pulls in L_lmk by the inverse of its fused views'
    variance (:func:`landmark_spread_weights`); off by default: once the targets
    are calibrated it gains nothing over equal weights on the demo (docs/benchmarks.md, "the
    demo's landmark error"). The result's
    ``alignment`` maps the target into the template frame, where the avatar lives."""
    cfg = config or FitConfig()
    tv, tf = check_target_mesh(target_vertices, target_faces)
    target_landmarks, detection = _target_landmarks(template, tv, tf, cfg, target_landmarks)
    alignment, info, rows, lm_target, detection = align_target_mesh(
        template, tv, tf, cfg, target_landmarks=target_landmarks, align=align,
        detection=detection)
    aligned = alignment.apply(tv)
    lm_aligned = None if lm_target is None else alignment.apply(lm_target)
    weights = None
    doubtful = doubtful_detection(detection)
    if detection is not None and lm_aligned is not None:
        if symmetrize_detected:
            lm_aligned, info["landmark_symmetry"] = symmetric_landmark_targets(
                template, rows, lm_aligned, aligned, tf)
        if calibrate_detected and doubtful:
            # The calibration takes the detector's error on the target for its error on the
            # template, true of a face read with confidence; a doubtful reading's error is its
            # own (the ogre sculpt's, in every pose: calibrated, its fit's chamfer 2.19 ->
            # 5.79 % of the head height, self-intersection 0.12 -> 3.63 %)
            info["template_reading"] = {"skipped": "the target's reading is doubtful"}
        elif calibrate_detected:
            reading, info["template_reading"] = template_reading(template, symmetrize_detected)
            if reading is not None:
                rows, lm_aligned = calibrated_landmark_targets(template, rows, lm_aligned,
                                                               reading, aligned, tf)
        gate = DOUBTFUL_LANDMARK_RESIDUAL_GATE if doubtful else LANDMARK_RESIDUAL_GATE
        kept_rows, lm_aligned = detected_landmark_targets(template, rows, lm_aligned, gate)
        info["landmark_targets"] = {"kept": int(len(kept_rows)), "of": int(len(rows)),
                                    "residual_gate": gate}
        if weigh_detected and "spread" in target_landmarks:
            # in the target's units: the weights are ratios
            spread_of = dict(zip(np.asarray(target_landmarks["ids"]).tolist(),
                                 np.asarray(target_landmarks["spread"]).tolist(), strict=True))
            spread = np.array([spread_of[int(i)] for i in template.landmarks.ids[kept_rows]])
            weights = landmark_spread_weights(spread, detection["interocular"])
        rows = kept_rows
    dev = torch_device(cfg.device)
    cams = head_cameras(np.concatenate([template.vertices, aligned]), cfg.views, cfg.seed,
                        cfg.cameras.elevation_range, cfg.cameras.azimuth_range,
                        cfg.cameras.fov, device=dev)
    reference = render_reference_views(aligned, tf, cams, cfg.resolution,
                                       depth=cfg.reference.depth > 0)
    points = None
    if cfg.reference.chamfer > 0:
        points = L.surface_points(aligned, tf, *L.sample_surface(
            aligned, tf, cfg.reference.chamfer_samples, cfg.seed))
    result = fit_views(template, reference, cfg, target_landmarks=lm_aligned,
                       landmark_rows=rows, landmark_weights=weights, target_points=points,
                       progress=progress,
                       gradient_hook=gradient_hook)
    result.alignment, result.alignment_info = alignment, info
    return result
