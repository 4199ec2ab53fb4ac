"""Text-to-avatar generation (HeadEvolver, sections 3.2 and 4.1): deform a template through its
per-face vector field ``H = W J`` and paint an albedo map, guided by score distillation from a
ControlNet-conditioned Stable Diffusion model; local geometry edits and texture-only edits.

One iteration (:meth:`AvatarPipeline.step`) is either a *geometry* step or a *texture* step
(:meth:`AvatarPipeline.stage_of` says which):

- cameras sampled around the head (azimuth, sin-uniform elevation, field of view, distance
  relative to the framing distance, a small jitter of the look-at point) and a light near each
  camera;
- geometry: ``H`` -> Poisson solve -> vertices -> a camera-space normal render or a Lambertian
  render with a uniform albedo (chosen per step with ``normal_probability``); texture: the fixed
  mesh rendered with the albedo map ``sigmoid(logits)`` under the same light;
- the ControlNet condition per view: the current mesh's landmarks projected with that view's
  camera, drawn as MediaPipe's face annotation, landmarks hidden by the head left out (a
  landmark is hidden when the rendered depth at its pixel is nearer than it);
- SDS on the renders, then the regularizers of geometry steps: ``λ_lmk L_lmk`` (landmarks
  against the start shape's), ``λ_op L_op`` (opacity against a reference mesh refreshed from
  the current one every ``contour_refresh`` steps);
- NaN/Inf check of the losses and gradients (the run stops with the last good state saved),
  Adam (J lr 0.01, W lr 0.015 by default; texture its own Adam), then symmetry through the
  template's mirror map (``hew.objectives.symmetrize_deformation``) and, for edits, the frozen
  faces or texels put back exactly.

The SDS gradient reaches the renders through the guidance (VAE encoder) and then the engine
(rasterizer, Poisson solve) through one extra vector-Jacobian product, which splits the time of
the two exactly and costs nothing.

:meth:`AvatarPipeline.run` adds the tool around it: a progress bar with the loss terms and it/s,
preview grids every ``preview_every`` steps, checkpoints every ``checkpoint_every`` steps
(``resume`` continues exactly: parameters, optimiser moments, every random generator, the
contour reference, the step), and the outputs (``hew.run.outputs``): ``avatar.obj`` / ``.mtl`` /
``albedo.png``, ``avatar.glb`` (morph targets transferred), ``landmarks.json``, ``parts.json``,
``config.yaml``, ``metrics.json``, ``previews/``, ``turntable.gif``, and beside them
``avatar_state.pt`` + ``template.npz``, from which ``edit`` and ``texture`` start.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from hew import objectives as L
from hew.device import to_device, torch_device, warp_alias
from hew.run import outputs
from hew.templates.accessories import display_parts, place_accessories
from hew.templates.base import mirror_plane

if TYPE_CHECKING:
    from hew.iteration import StepInputs
from hew.generate.condition import landmark_condition, part_faces_of, uv_region_mask
from hew.generate.config import (
    CHECKPOINT_DIR,
    CHECKPOINT_FORMAT,
    DEFAULT_TEXTURE_SIZE,
    STATE_FILE,
    TEMPLATE_FILE,
    GenerateConfig,
    GenerateError,
    NonFiniteLossError,
)

__all__ = [
    "AvatarPipeline",
    "load_guidance",
]


def load_guidance(config: GenerateConfig, device=None, progress: bool = True):
    """``hew.guidance.SDSGuidance`` from ``config.models`` / ``config.sds_config`` (seeded with
    ``config.seed``), with the prompt set (``progress=False``: without the libraries' loading
    bars). Raises ``GuidanceUnavailable`` (nothing loaded,
    nothing written) when the weights cannot be had. ``config.models`` then records the
    sources exactly (``GuidanceModels.resolved``: absolute paths, hub revisions), so that
    config.yaml says which weights made the run, also when they came from ``HEW_*``."""
    from hew.guidance import DEFAULT_NEGATIVE_PROMPT, SDSGuidance

    if not config.prompt or not config.prompt.strip():
        raise GenerateError("a prompt is needed, e.g. hew generate \"a goblin\"")
    models, sds_cfg = config.models, config.sds_config  # typed and checked by the config
    if not progress:
        from hew.guidance.weights import hide_loading_bars

        hide_loading_bars()
    guidance = SDSGuidance.from_pretrained(models, sds_cfg, device=torch_device(
        config.device if device is None else device))
    config.models = models.resolved()
    negative = DEFAULT_NEGATIVE_PROMPT if config.negative_prompt is None \
        else config.negative_prompt
    guidance.set_prompt(config.prompt, negative)
    return guidance


# --------------------------------------------------------------------------------------------
# The pipeline


def _logit(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(1e-3, 1 - 1e-3)
    return torch.log(x) - torch.log1p(-x)


class AvatarPipeline:
    """The optimisation of one avatar (see the module notes).

    template: a ``HeadTemplate`` (landmarks give the condition and L_lmk; a mirror map gives
    symmetry; UVs give the texture); guidance: an ``SDSGuidance`` with its prompt set (or any
    callable with its signature); config: a ``GenerateConfig``.
    start: where the deformation starts, {"j", "w", "centroids" | "offsets", "texture"
    (logits)} tensors (``load_avatar``'s state; default the template itself and the
    config's texture init); the landmark and contour references are taken from that start.
    """

    def __init__(self, template, guidance, config: GenerateConfig, *,
                 start: dict | None = None, model=None):
        from hew.geometry.model import DeformModel
        from hew.geometry.solvers import make_solver, use_one_refinement_step
        from hew.render.ops import edge_wings

        start = start or {}
        config = _with_texture_size(config, start.get("texture"))
        self.template, self.guidance, self.config = template, guidance, config
        cfg = config
        self.device = torch_device(cfg.device)
        dev = self.device
        self.geometry_enabled = cfg.geometry_until > 0
        self.texture_enabled = cfg.texture_from < 1.0
        if self.texture_enabled and template.uv is None:
            raise GenerateError(
                f"template {template.name!r} has no UVs, so no albedo map: set texture_from: 1.0 "
                "(geometry only) or use a template with UVs")
        if template.landmarks is None or not np.any(template.landmarks.ids < 478):
            raise GenerateError(f"template {template.name!r} has no MediaPipe landmarks: the "
                                "ControlNet condition and L_lmk need them")
        if model is None:
            model = DeformModel(template.vertices, template.faces,
                                device=warp_alias(dev),
                                dtype="float32")
        self.model = model
        self.solver = None
        if cfg.deformation.mode != "displacement":
            self.solver = make_solver(model)
            use_one_refinement_step(self.solver)
        kw = {"device": dev, "dtype": torch.float32}
        take = {k: start[k].to(**kw).clone() for k in ("j", "w", "centroids", "offsets")
                if start.get(k) is not None}
        if "mode" in start and start["mode"] != cfg.deformation.mode:
            raise GenerateError(f"the avatar was made with mode {start['mode']!r}; an edit must "
                                f"keep it (got {cfg.deformation.mode!r})")
        self.state = model.state(cfg.deformation.mode, **take)
        self.iteration = None  # the geometry step, built below once its terms are
        self.faces = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
        self.wings = edge_wings(self.faces)
        v0 = template.vertices
        self.diag = float(np.linalg.norm(v0.max(0) - v0.min(0)))
        self.center = 0.5 * (v0.min(0) + v0.max(0))
        self.radius = 0.5 * self.diag

        start_vertices = self._deformed()
        ids, wts = template.landmarks.vertex_weights(template.faces)
        self.lm_ids = torch.as_tensor(ids, device=dev)  # on the device once: no per-step copy
        self.lm_weights = torch.as_tensor(wts, dtype=torch.float32, device=dev)
        self.landmarks = L.LandmarkRegularizer(
            template, reference=L.landmark_points(start_vertices, self.lm_ids, self.lm_weights
                                                  ).cpu().numpy(), device=dev)
        self.contour = L.EvolvingContour(start_vertices, self.faces,
                                         cfg.regularizers.contour_refresh)

        # Symmetry through the template's mirror map (faces for J/W, vertices for offsets).
        self.face_mirror = None
        if cfg.deformation.symmetrize and template.mirror is not None:
            self.mirror_center = mirror_plane(v0, template.mirror)
            self.face_mirror = torch.as_tensor(  # on the device once: no per-step copy
                template.mirror if cfg.deformation.mode == "displacement"
                else L.mirror_faces(template.faces, template.mirror), device=dev).long()

        # Edits: the faces (or vertices) whose parameters may change.
        self.frozen = None
        self.texture_region = None
        if cfg.parts is not None:
            part_faces = part_faces_of(template, cfg.parts)
            if cfg.stage == "edit" or (cfg.stage == "generate" and self.geometry_enabled):
                if cfg.deformation.mode == "displacement":
                    free = np.zeros(template.num_vertices, bool)
                    free[np.unique(template.faces[part_faces])] = True
                else:
                    free = part_faces
                self.free = torch.as_tensor(free, device=dev)
                self.frozen = {k: v.detach().clone() for k, v in self._geometry_params().items()}
            if self.texture_enabled and cfg.stage != "edit":
                self.texture_region = uv_region_mask(template, part_faces, cfg.texture_size,
                                                     device=dev)

        self.texture_logits = None
        if self.texture_enabled or start.get("texture") is not None:
            self.texture_logits = self._initial_texture(start.get("texture"))
        self.texture_start = (None if self.texture_logits is None
                              else self.texture_logits.detach().clone())

        self.iteration = self._geometry_iteration() if self.geometry_enabled else None
        self.geometry_optimizer = None if self.iteration is None else self.iteration.optimizer
        self.texture_optimizer = None
        if self.texture_enabled:
            self.texture_logits.requires_grad_(True)
            self.texture_optimizer = torch.optim.Adam([self.texture_logits], lr=cfg.lr_texture,
                                                      fused=self._fused_adam())

        self.rng = np.random.default_rng(cfg.seed)
        self.step_index = 0
        self.history: list[dict] = []
        self.elapsed = 0.0
        self.timing = {"guidance": 0.0, "engine": 0.0, "steps": 0}
        self._fixed_vertices: torch.Tensor | None = None
        self._pending: dict | None = None  # the step step_async left running
        self._issued: list[dict] = []  # snapshots of the steps not finished yet (rewind)

    # ---- parameters

    def parameters(self) -> dict[str, torch.Tensor]:
        """The deformation's parameters by name: zero-copy torch views of ``self.state``'s
        Warp buffers (``DeformState.torch_parameters``; writing them moves the state)."""
        return self.state.torch_parameters()

    def _geometry_params(self) -> dict[str, torch.Tensor]:
        p = dict(self.parameters())
        if self.config.deformation.lr_centroid <= 0 or self.frozen is not None:
            p.pop("centroids", None)  # the head stays where it is (and an edit moves nothing)
        return p

    def _geometry_groups(self) -> list[dict]:
        """The geometry optimiser's groups (``hew.iteration.adam_groups``), in group order."""
        from hew.iteration import adam_groups

        cfg = self.config
        d = cfg.deformation
        return adam_groups(self._geometry_params(), lr_j=d.lr_j, lr_w=d.lr_w,
                           lr_centroid=d.lr_centroid, lr_offsets=d.lr_offsets, diag=self.diag)

    def _set_learning_rates(self) -> None:
        """The config's learning rates on the optimisers (a checkpoint's optimiser state
        brings the rates it was saved with; a resumed run may have changed them)."""
        if self.geometry_optimizer is not None:
            for group, want in zip(self.geometry_optimizer.param_groups,
                                   self._geometry_groups(), strict=True):
                group["lr"] = want["lr"]
        if self.texture_optimizer is not None:
            self.texture_optimizer.param_groups[0]["lr"] = self.config.lr_texture

    def _geometry_iteration(self):
        """The geometry step as a ``hew.iteration.GeometryIteration``: the step's views and
        render (``_geometry_render``), the SDS, landmark and contour terms, Adam over
        ``_geometry_groups``, the edit's gradient mask before the update and the symmetry and
        frozen faces after it. On CUDA with a capturable solver its engine part is captured
        (CUDA graphs replayed every step); on the CPU the same code runs eagerly."""
        from hew.iteration import GeometryIteration

        cfg = self.config
        terms = {"sds": self._sds_term}
        if cfg.regularizers.landmark > 0:
            terms["landmark"] = lambda x: cfg.regularizers.landmark * self.landmarks(x.vertices)
        if cfg.regularizers.contour > 0:
            terms["contour"] = lambda x: cfg.regularizers.contour * self.contour.loss(
                x.rendered["mask"], x.cameras, cfg.resolution, x.step, x.vertices)
        it = GeometryIteration(
            self.model, self.solver, self.state, render=self._geometry_render,
            views=lambda step: self._views, terms=terms,
            optimizer=lambda p: torch.optim.Adam(self._geometry_groups(),
                                                 fused=self._fused_adam()),
            before_update=self._before_geometry_update, after_update=self._after_geometry_update)
        if it.capturable:
            it.capture()
        return it

    def _deformed(self) -> torch.Tensor:
        """The vertices [V, 3] of the current parameters (a copy, no gradient)."""
        from hew.geometry.deform import deform, torch_stream_scope

        if self.iteration is not None:
            return self.iteration.current_vertices()
        with torch_stream_scope(self.model.device):
            deform(self.model, self.solver, self.state)
        return self.state.vertices_torch().clone()

    def _fused_adam(self) -> bool | None:
        # On CUDA one fused kernel updates every parameter (the default, foreach, issues about
        # ten per step); the CPU keeps torch's default.
        return True if self.device.type == "cuda" else None

    def _initial_texture(self, logits: torch.Tensor | None) -> torch.Tensor:
        cfg, dev, size = self.config, self.device, self.config.texture_size
        if logits is not None:
            t = logits.to(dev, torch.float32)
            if t.shape[:2] != (size, size):
                t = torch.nn.functional.interpolate(t.permute(2, 0, 1)[None], (size, size),
                                                    mode="bilinear", align_corners=False)
                t = t[0].permute(1, 2, 0)
            return t.contiguous().clone()
        tex = self.template.material.texture
        if cfg.texture_init == "template" and tex is not None:
            t = torch.as_tensor(np.asarray(tex), device=dev)
            t = (t.float() / 255.0 if t.dtype == torch.uint8 else t.float())[..., :3]
            t = torch.nn.functional.interpolate(t.permute(2, 0, 1)[None], (size, size),
                                                mode="area")[0].permute(1, 2, 0)
            return _logit(t).contiguous()
        return torch.zeros(size, size, 3, device=dev)  # sigmoid(0) = 0.5: a mid grey

    def albedo(self) -> torch.Tensor | None:
        """The albedo map [T, T, 3] in [0, 1] (None without a texture)."""
        return None if self.texture_logits is None else torch.sigmoid(self.texture_logits)

    def vertices(self) -> torch.Tensor:
        """The current vertices [V, 3] (no gradient)."""
        return self._deformed()

    # ---- schedule and cameras

    def stage_of(self, step: int) -> str:
        """"geometry" or "texture": which parameters ``step`` optimises."""
        n = self.config.steps
        geo = self.geometry_enabled and step < self.config.geometry_until * n
        tex = self.texture_enabled and step >= self.config.texture_from * n
        if geo and tex:
            return "geometry" if step % 2 == 0 else "texture"
        if tex:
            return "texture"
        if geo:
            return "geometry"
        raise GenerateError(f"step {step} optimises nothing: check geometry_until and "
                            "texture_from")

    def sample_cameras(self, batch: int):
        """``batch`` cameras around the head (see GenerateConfig's camera fields)."""
        from hew.render.cameras import sample_orbit_cameras

        cfg = self.config
        fov = self.rng.uniform(*cfg.cameras.fov_range)
        fit = self.radius / math.sin(math.radians(fov) * 0.5)
        r0, r1 = (fit * cfg.cameras.distance_range[0], fit * cfg.cameras.distance_range[1])
        # built on the host (so the lights below need no read-back from the GPU), then moved
        return sample_orbit_cameras(
            batch, self.rng, cfg.cameras.azimuth_range, cfg.cameras.elevation_range, (r0, r1),
            (fov, fov),
            target=tuple(self.center), target_jitter=cfg.cameras.target_jitter * self.diag,
            near=max(r0 - 2 * self.radius, 1e-3 * r0) * 0.5, far=(r1 + 2 * self.radius) * 2,
            device="cpu")

    def condition(self, vertices: torch.Tensor, cameras, rast: torch.Tensor) -> torch.Tensor:
        """The ControlNet condition [B, R, R, 3] at the guidance's resolution R."""
        cfg = self.config
        size = int(getattr(self.guidance, "resolution", rast.shape[1]))
        # Visibility tolerance: 1 % of the head plus two pixel footprints at the farthest
        # camera the settings allow (from the settings, so nothing is read back from the GPU).
        fov_lo, fov_hi = cfg.cameras.fov_range
        dist = self.radius / math.sin(math.radians(min(fov_lo, 30.0)) * 0.5) * max(
            cfg.cameras.distance_range[1], 1.05)
        pixel = 2.0 * dist * math.tan(math.radians(max(fov_hi, 30.0)) * 0.5) / rast.shape[1]
        tolerance = 0.01 * self.diag + 2.0 * pixel
        return landmark_condition(self.template, vertices, cameras, rast, size, tolerance,
                                  self.lm_ids, self.lm_weights)[0]

    # ---- one iteration

    def _sync(self) -> None:
        if self.config.profile and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def step(self) -> dict:
        """One iteration; returns its loss terms (floats) and ``"stage"``."""
        self.step_async()
        return self.flush()[-1]

    def step_async(self) -> list[dict]:
        """One iteration without waiting for its results: the GPU runs it while the host goes
        on to the next (the step's own read-back would idle the GPU while the host issues the
        next step's first kernels). Its loss terms and finiteness check are read one step
        later; returns the records finished meanwhile (the previous step's, if any).

        A step found non-finite is undone from a copy of the state taken before it (the step
        after it, already run, is discarded too) and NonFiniteLossError names it, as ``step``
        does. ``flush`` finishes the last step."""
        # the copy is kept until the step is finished (``rewind``)
        self._issued.append(self._snapshot(self.stage_of(self.step_index)))
        pending = self._run_step()
        previous, self._pending = self._pending, pending
        if previous is None:
            return []
        return [self._finish(previous)]

    def flush(self) -> list[dict]:
        """Finish the step ``step_async`` left running (waits for it); returns its record."""
        pending, self._pending = self._pending, None
        return [] if pending is None else [self._finish(pending)]

    def _stage_state(self, stage: str):
        """The parameters a ``stage`` step changes (by name) and their optimiser."""
        if stage == "geometry":
            return dict(self.parameters()), self.geometry_optimizer
        return {"texture": self.texture_logits}, self.texture_optimizer

    def rewind(self, keep_pending: bool = False) -> None:
        """Undo every step issued and not finished (newest first; one may have been cut off
        half-way, by Ctrl-C): the state, random generators included, is then as after the
        last finished step, from which a resumed run continues exactly. ``keep_pending``
        keeps the step ``step_async`` left running when it is the next to finish (it was
        issued whole; ``flush`` finishes it)."""
        done = len(self.history)  # the steps finished, the resumed ones included
        pending = self._pending
        if keep_pending and pending is not None and pending["step"] == done:
            done += 1
        else:
            pending = None
        for snapshot in reversed(self._issued):
            if snapshot["step"] >= done:
                self._restore(snapshot)
        self._issued = [s for s in self._issued if s["step"] < done]
        self._pending = pending

    def _snapshot(self, stage: str) -> dict:
        """Copies of what a ``stage`` iteration changes (its parameters, their optimiser's
        state, the random generators it draws from, the contour reference it may refresh),
        so a step found non-finite one step late, or cut off, can be undone."""
        def copy(v):
            return v.detach().clone() if torch.is_tensor(v) else v

        live, opt = self._stage_state(stage)
        return {"step": self.step_index, "stage": stage,
                "params": {k: v.detach().clone() for k, v in live.items()},
                "optim": {id(p): {k: copy(v) for k, v in st.items()}
                          for p, st in opt.state.items()},
                "fixed_vertices": self._fixed_vertices, "rng": self._rng_state(),
                "contour": (self.contour.reference, self.contour.refreshed_at)}

    @torch.no_grad()
    def _restore(self, snapshot: dict) -> None:
        live, opt = self._stage_state(snapshot["stage"])
        for k, v in live.items():
            v.copy_(snapshot["params"][k])
        saved = snapshot["optim"]
        for group in opt.param_groups:
            for p in group["params"]:
                if id(p) in saved:
                    opt.state[p] = saved[id(p)]
                else:  # the optimiser had not stepped it yet
                    opt.state.pop(p, None)
        self.step_index = snapshot["step"]
        self._fixed_vertices = snapshot["fixed_vertices"]
        self._set_rng_state(snapshot["rng"])
        self.contour.reference, self.contour.refreshed_at = snapshot["contour"]

    def _run_step(self) -> dict:
        """Issue one iteration (views, forward, SDS, backward, update); returns what
        ``_finish`` reads back: the loss terms and the finiteness flag on the device, copied to
        the host without waiting."""
        step = self.step_index
        stage = self.stage_of(step)
        t_start = time.perf_counter()
        self._draw_views(stage)
        if stage == "geometry":
            terms = self._geometry_step()
        else:
            terms = self._texture_step(step)
        pending = self._issue_readback(step, stage, terms)
        self._sync()
        t_end = time.perf_counter()
        t_guidance, t_engine = self._guidance_window
        self.timing["guidance"] += t_engine - t_guidance
        self.timing["engine"] += (t_guidance - t_start) + (t_end - t_engine)
        self.timing["steps"] += 1
        self.step_index += 1
        return pending

    # the stages of one iteration

    def _draw_views(self, stage: str) -> None:
        """The step's cameras and lights, and for geometry the render's kind (normal or
        Lambertian): every random draw of a step's views, in this order."""
        from hew import render

        cfg = self.config
        cams = self.sample_cameras(cfg.views_per_step)
        light = render.random_light_directions(cams, self.rng, cfg.light_angle)
        normal = stage == "geometry" and bool(self.rng.random() < cfg.normal_probability)
        self._views = (cams.to(self.device), {"light": to_device(light, self.device),
                                              "normal": normal})

    def _geometry_render(self, vertices: torch.Tensor, cams) -> dict:
        """The geometry step's render of ``vertices [V, 3]``: camera-space normals or a
        Lambertian shading with a uniform albedo (``_draw_views`` chose)."""
        from hew import render

        cfg, draw = self.config, self._views[1]
        if draw["normal"]:
            return render.shade(vertices, self.faces, cams, cfg.resolution, "normal_camera",
                                self.wings, background=cfg.background, validate=False)
        return render.shade(vertices, self.faces, cams, cfg.resolution, "lambertian",
                            self.wings, albedo=cfg.albedo, light_dir=draw["light"],
                            ambient=cfg.ambient, background=cfg.background, validate=False)

    def _guide(self, images: torch.Tensor, vertices: torch.Tensor, cams, rast: torch.Tensor,
               step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """SDS on ``images [B, R, R, 3]``: ``(sds, pull-back)``, the loss value (detached) and
        ``(images * dSDS/dimages).sum()``, whose backward takes the SDS gradient through the
        engine. The guidance runs on a detached copy, so its time and the engine's split
        exactly (``_guidance_window``); its diagnostics go to ``_guidance_info``."""
        cfg = self.config
        condition = self.condition(vertices.detach(), cams, rast)
        self._sync()
        t_guidance = time.perf_counter()
        leaf = images.detach().requires_grad_(True)
        sds, self._guidance_info = self.guidance(leaf, condition, cams.azimuth, cams.elevation,
                                                 step, cfg.steps)
        (cfg.sds * sds).backward()
        self._sync()
        self._guidance_window = (t_guidance, time.perf_counter())
        return sds.detach(), (images * leaf.grad).sum()

    def _sds_term(self, x: StepInputs) -> torch.Tensor:
        """The geometry step's SDS term: the SDS value, with the gradient of the pull-back
        (its value adds exactly zero)."""
        sds, pull = self._guide(x.rendered["image"], x.vertices, x.cameras, x.rendered["rast"],
                                x.step)
        return (pull - pull.detach()) + sds

    def _before_geometry_update(self, step: int, params: dict) -> None:
        """After the backward: the finiteness check of the gradients (read back with the
        terms), then an edit's frozen faces get no gradient."""
        learned = self._geometry_params()
        self._grad_checks = [torch.isfinite(p.grad).all() for p in learned.values()
                             if p.grad is not None]
        if self.frozen is not None:
            for p in learned.values():
                if p.grad is not None:
                    p.grad[~self.free] = 0

    @torch.no_grad()
    def _after_geometry_update(self, step: int) -> None:
        """After the update: symmetry through the mirror map, an edit's frozen faces put
        back exactly."""
        from hew.iteration import TorchStateView

        if self.face_mirror is not None:
            L.symmetrize_deformation(TorchStateView(self.state), self.face_mirror, 0,
                                     self.mirror_center)
        if self.frozen is not None:
            for name, p in self._geometry_params().items():
                p[~self.free] = self.frozen[name][~self.free]

    def _geometry_step(self) -> dict[str, torch.Tensor]:
        """One geometry iteration (``self.iteration``); its loss terms on the device."""
        self._fixed_vertices = None
        terms = self.iteration.step()
        terms.pop("total")
        return terms

    def _texture_step(self, step: int) -> dict[str, torch.Tensor]:
        """One texture iteration on the fixed mesh; its loss terms on the device."""
        from hew import render

        cfg = self.config
        cams, draw = self._views
        self.texture_optimizer.zero_grad(set_to_none=True)
        if self._fixed_vertices is None:
            self._fixed_vertices = self.vertices()
        verts = self._fixed_vertices
        out = render.shade(verts, self.faces, cams, cfg.resolution, "textured", self.wings,
                           uv=self._uv(), uv_tri=self._uv_faces(), tex=self.albedo(),
                           light_dir=draw["light"], ambient=cfg.texture_ambient,
                           background=cfg.background, validate=False)
        sds, pull = self._guide(out["image"], verts, cams, out["rast"], step)
        pull.backward()
        self._grad_checks = [torch.isfinite(self.texture_logits.grad).all()]
        # The update goes ahead before the check is read: a non-finite step is undone from
        # the snapshot when it is (see step_async).
        if self.texture_region is not None:
            self.texture_logits.grad.mul_(self.texture_region)
        self.texture_optimizer.step()
        if self.texture_region is not None:
            with torch.no_grad():
                keep = self.texture_region <= 0
                self.texture_logits[keep.expand_as(self.texture_logits)] = \
                    self.texture_start[keep.expand_as(self.texture_start)]
        return {"sds": sds}

    def _issue_readback(self, step: int, stage: str, terms: dict[str, torch.Tensor]) -> dict:
        """One read-back per step, issued without waiting: the terms, the finiteness check of
        the terms and the gradients, the SDS diagnostics."""
        info = self._guidance_info
        checks = [torch.isfinite(v).all() for v in terms.values()] + self._grad_checks
        extra_keys = [k for k in ("grad_norm", "timesteps") if k in info]
        extra = [torch.as_tensor(info[k], device=self.device).reshape(-1)[0].float()
                 for k in extra_keys]
        values = torch.stack([*(v.detach().float() for v in terms.values()),
                              torch.stack(checks).all().float(), *extra])
        host = values.to("cpu", non_blocking=True)
        event = None
        if self.device.type == "cuda":
            event = torch.cuda.Event()
            event.record()
        return {"step": step, "stage": stage, "terms": list(terms), "extra": extra_keys,
                "values": host, "event": event}

    def _finish(self, pending: dict) -> dict:
        """Read a step's results back (waits for them), check them, record them. A
        non-finite step is undone, and with it the step issued after it (``rewind``)."""
        if pending["event"] is not None:
            pending["event"].synchronize()
        values = pending["values"].tolist()
        terms = pending["terms"]
        record = dict(zip(terms, values[:len(terms)], strict=True))
        finite = values[len(terms)]
        for k, value in zip(pending["extra"], values[len(terms) + 1:], strict=True):
            record["grad_norm" if k == "grad_norm" else "t"] = value
        if finite < 1.0:
            self.rewind()
            raise NonFiniteLossError(
                f"the loss or a gradient became NaN/Inf at step {pending['step']} "
                f"({pending['stage']}: {outputs.format_terms(record)})")
        record["stage"] = pending["stage"]
        self.history.append(record)
        self._issued = [s for s in self._issued if s["step"] > pending["step"]]
        return record

    def _uv(self) -> torch.Tensor:
        if not hasattr(self, "_uv_t"):
            self._uv_t = torch.as_tensor(self.template.uv, dtype=torch.float32,
                                         device=self.device)
            self._uv_faces_t = torch.as_tensor(self.template.uv_faces, dtype=torch.int32,
                                               device=self.device)
        return self._uv_t

    def _uv_faces(self) -> torch.Tensor:
        self._uv()
        return self._uv_faces_t

    # ---- checkpoints

    def state_dict(self) -> dict:
        """Everything the run needs to continue exactly (see ``load_state_dict``)."""
        params = {k: v.detach().clone() for k, v in self.parameters().items()}
        if self.texture_logits is not None:
            params["texture"] = self.texture_logits.detach().clone()
        return {
            "format": CHECKPOINT_FORMAT,
            "step": self.step_index,
            "config": self.config.to_dict(),
            "mode": self.config.deformation.mode,
            "params": params,
            "optimizers": {
                "geometry": None if self.geometry_optimizer is None
                else self.geometry_optimizer.state_dict(),
                "texture": None if self.texture_optimizer is None
                else self.texture_optimizer.state_dict(),
            },
            "contour": {"reference": self.contour.reference.detach().clone(),
                        "refreshed_at": self.contour.refreshed_at},
            "landmark_reference": self.landmarks.reference.detach().clone(),
            "frozen": None if self.frozen is None else dict(self.frozen),
            "texture_start": self.texture_start,
            "rng": self._rng_state(),
            "history": self.history,
            "elapsed": self.elapsed,
            "timing": dict(self.timing),
        }

    @torch.no_grad()
    def load_state_dict(self, data: dict) -> None:
        """Continue from ``state_dict()``'s output (a checkpoint)."""
        if data.get("format") != CHECKPOINT_FORMAT:
            raise GenerateError(f"not a hew generation checkpoint (format "
                                f"{data.get('format')!r})")
        if data["mode"] != self.config.deformation.mode:
            raise GenerateError(f"the checkpoint has mode {data['mode']!r}, this run "
                                f"{self.config.deformation.mode!r}")
        for k, v in self.parameters().items():
            v.copy_(data["params"][k].to(v.device))
        if self.texture_logits is not None and "texture" in data["params"]:
            self.texture_logits.copy_(data["params"]["texture"].to(self.device))
        if data["optimizers"]["geometry"] is not None and self.geometry_optimizer is not None:
            self.geometry_optimizer.load_state_dict(data["optimizers"]["geometry"])
        if data["optimizers"]["texture"] is not None and self.texture_optimizer is not None:
            self.texture_optimizer.load_state_dict(data["optimizers"]["texture"])
        self._set_learning_rates()
        self.contour.reference = data["contour"]["reference"].to(self.device)
        self.contour.refreshed_at = int(data["contour"]["refreshed_at"])
        self.landmarks.reference = data["landmark_reference"].to(self.device)
        if data.get("frozen") is not None:
            self.frozen = {k: v.to(self.device) for k, v in data["frozen"].items()}
        if data.get("texture_start") is not None:
            self.texture_start = data["texture_start"].to(self.device)
        self._set_rng_state(data["rng"])
        self.step_index = int(data["step"])
        self.history = list(data["history"])
        self.elapsed = float(data["elapsed"])
        self.timing = dict(data["timing"])
        self._fixed_vertices = None
        self._issued, self._pending = [], None

    def _rng_state(self) -> dict[str, Any]:
        """The states of every random generator a step draws from (cameras, lights and the
        render choice; torch's; the guidance's timesteps and noise)."""
        rng: dict[str, Any] = {"numpy": self.rng.bit_generator.state,
                               "torch": torch.get_rng_state()}
        gen = getattr(self.guidance, "generator", None)
        if isinstance(gen, torch.Generator):
            rng["guidance"] = gen.get_state()
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        return rng

    def _set_rng_state(self, rng: dict[str, Any]) -> None:
        self.rng.bit_generator.state = rng["numpy"]
        torch.set_rng_state(rng["torch"].cpu())
        gen = getattr(self.guidance, "generator", None)
        if "guidance" in rng and isinstance(gen, torch.Generator):
            gen.set_state(rng["guidance"].cpu())  # generator states live on the host
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"].cpu(), self.device)

    def save_checkpoint(self, out: str | Path) -> Path:
        """``out/checkpoints/step_NNNNNN.pt`` (older ones beyond ``keep_checkpoints`` go)."""
        if self._pending is not None:
            try:
                self.flush()  # the state saved is that of finished steps only
            except NonFiniteLossError:
                pass  # that step is undone: the state before it is saved
        folder = Path(out) / CHECKPOINT_DIR
        path = outputs.save_checkpoint(folder / f"step_{self.step_index:06d}.pt",
                                       self.state_dict())
        for old in sorted(folder.glob("step_*.pt"))[:-self.config.keep_checkpoints]:
            old.unlink()
        return path

    # ---- previews

    @torch.no_grad()
    def preview(self, resolution: int | None = None) -> np.ndarray:
        """A grid [rows * R, 4 R, 3]: normals, uniform-albedo shading, textured (when there is
        a texture) and the ControlNet condition, from the front, three-quarter, side and back."""
        from hew import render

        res = resolution or self.config.preview_resolution
        verts = self.vertices()
        cams = outputs.framing_cameras(verts.cpu().numpy(), [0.0, 40.0, 90.0, 180.0],
                                       device=self.device)
        v_np = verts.cpu().numpy()
        parts = None
        if self.template.accessories:  # eyes and teeth follow the head, for display only
            parts = display_parts(place_accessories(self.template, v_np.astype(np.float64)))
        normals = render.shade(verts, self.faces, cams, res, "normal_camera", self.wings,
                               background=1.0)
        rows = [normals["image"].clamp(0, 1).cpu().numpy(),
                outputs.shaded_views(v_np, self.template.faces, cams, res, accessories=parts)]
        if self.texture_logits is not None:
            rows.append(outputs.shaded_views(v_np, self.template.faces, cams, res,
                                             uv=self.template.uv, uv_faces=self.template.uv_faces,
                                             texture=self.albedo().cpu().numpy(),
                                             accessories=parts))
        cond = self.condition(verts, cams, normals["rast"])
        if cond.shape[1] != res:
            cond = torch.nn.functional.interpolate(cond.permute(0, 3, 1, 2), (res, res),
                                                   mode="nearest").permute(0, 2, 3, 1)
        rows.append(cond.cpu().numpy())
        return outputs.image_grid(rows)

    # ---- the run

    def run(self, out: str | Path, *, resume: bool = False, force: bool = False,
            progress: bool = True, callback: Callable[[int, dict, AvatarPipeline], None]
            | None = None) -> dict:
        """Optimise to ``config.steps`` and write every output as a run in ``out``; returns
        the metrics. The run is written into ``<out>.partial`` (checkpoints included) and
        renamed to ``out`` when complete (``hew.run.outputs.RunFolder``); ``resume`` continues
        from the newest checkpoint there. A finished run is not replaced without ``force``;
        neither is a run in progress started over without ``resume`` or ``force``.
        ``callback(step, record, pipeline)`` runs after every iteration (and its
        checkpoint)."""
        cfg = self.config
        with outputs.RunFolder(out, f"{cfg.stage} run", force=force, resume=resume,
                               error=GenerateError) as run:
            self._run(run.path, resume, progress, callback)
            return self.write_outputs(run.path)

    def _run(self, out: Path, resume: bool, progress: bool, callback) -> None:
        """The loop of :meth:`run` in the run folder in progress ``out``: previews and
        checkpoints there, a checkpoint at Ctrl-C or a non-finite step."""
        from hew.mesh.io import write_image

        cfg = self.config
        folder = out / CHECKPOINT_DIR
        existing = sorted(folder.glob("step_*.pt")) if folder.exists() else []
        if resume:
            if not existing:
                raise GenerateError(f"nothing to resume in {out}: no {CHECKPOINT_DIR}/step_*.pt")
            self.load_state_dict(outputs.load_checkpoint(existing[-1]))
            if self.step_index > cfg.steps:
                raise GenerateError(
                    f"steps is {cfg.steps}, but the run in {out} has done {self.step_index} "
                    f"steps ({existing[-1].name}): resume with --steps {self.step_index} or more")
        (out / "previews").mkdir(parents=True, exist_ok=True)
        outputs.write_config(out, cfg.to_dict())
        bar = outputs.progress_bar(cfg.steps, progress, cfg.stage, initial=self.step_index)
        if bar is not None and (getattr(self.guidance, "use_compile", False)
                                or getattr(self.guidance, "use_compile_vae", False)):
            # torch.compile runs inside the first steps: say why they are slow
            bar.set_postfix_str("compiling the guidance networks (first steps; a minute or "
                                "two, less with Inductor's cache warm)", refresh=True)
        started = time.perf_counter() - self.elapsed
        try:
            while self.step_index < cfg.steps:
                # Steps run one ahead of their read-back (step_async); where the state is
                # read (previews, checkpoints, the callback, the end) the last one is finished
                # first, so everything there is as after a synchronous step.
                records = self.step_async()
                n = self.step_index
                preview = n % cfg.preview_every == 0 and n < cfg.steps
                checkpoint = n % cfg.checkpoint_every == 0 and n < cfg.steps
                if preview or checkpoint or callback is not None or n >= cfg.steps:
                    records += self.flush()
                self.elapsed = time.perf_counter() - started
                if bar is not None and records:
                    shown = {k: v for k, v in records[-1].items() if k not in ("stage", "t")}
                    bar.set_postfix_str(f"{records[-1]['stage'][:3]} "
                                        f"{outputs.format_terms(shown)}", refresh=False)
                    bar.update(len(records))
                if preview:
                    write_image(out / "previews" / f"step_{n:06d}.png", self.preview())
                if checkpoint:
                    self.save_checkpoint(out)
                if callback is not None:
                    callback(n, records[-1], self)
        except NonFiniteLossError as exc:
            path = self.save_checkpoint(out)
            lower = " ".join(f"--set {k}={v / 2:g}" for k, v in (
                ("deformation.lr_j", cfg.deformation.lr_j),
                ("deformation.lr_w", cfg.deformation.lr_w), ("lr_texture", cfg.lr_texture)))
            raise NonFiniteLossError(
                f"{exc}. The last good state (step {self.step_index}) is saved in {path}; "
                f"continue it with lower learning rates, e.g. --resume {lower} (half of now), "
                "or a gradient clip, e.g. --resume --set sds_config.grad_clip=1") from exc
        except KeyboardInterrupt:
            # Ctrl-C may land inside a step, after it drew its cameras and noise or changed
            # the parameters: saved is the state after the last finished step
            self.rewind(keep_pending=True)
            path = self.save_checkpoint(out)
            print(f"\ninterrupted: state saved in {path}; continue with --resume")
            raise
        finally:
            if bar is not None:
                bar.close()

    def write_outputs(self, out: str | Path) -> dict:
        """The avatar files, previews, turntable, state for edits, config and metrics."""
        from hew.evaluate import drift
        from hew.mesh import quality
        from hew.mesh.io import write_image

        cfg, out = self.config, Path(out)
        t0 = time.perf_counter()
        v = self.vertices().double().cpu().numpy()
        albedo = self.albedo()
        texture = None if albedo is None else \
            np.round(albedo.detach().cpu().numpy() * 255).astype(np.uint8)
        avatar = outputs.avatar_template(self.template, v, texture=texture)
        outputs.write_avatar(avatar, out)
        self.template.save_npz(out / TEMPLATE_FILE)
        outputs.save_checkpoint(out / STATE_FILE, {
            "format": CHECKPOINT_FORMAT, "mode": cfg.deformation.mode,
            "params": {k: t.detach().cpu().clone() for k, t in self.parameters().items()},
            "texture": None if self.texture_logits is None
            else self.texture_logits.detach().cpu().clone(),
            "config": cfg.to_dict()})
        export_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_image(out / "previews" / "final.png", self.preview())
        if cfg.turntable:
            outputs.render_turntable(v, self.template.faces, out / "turntable.gif",
                                     cfg.turntable_frames, cfg.turntable_resolution,
                                     uv=self.template.uv if texture is not None else None,
                                     uv_faces=self.template.uv_faces, texture=texture,
                                     device=self.device,
                                     accessories=display_parts(avatar.accessories))
        preview_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        f = self.template.faces
        si = quality.self_intersections(v, f)
        tv = self.template.vertices
        m: dict[str, Any] = {
            "prompt": cfg.prompt, "stage": cfg.stage, "template": self.template.name,
            "mode": cfg.deformation.mode, "steps": self.step_index, "parts": cfg.parts,
            "vertices": int(len(v)), "faces": int(len(f)),
            "self_intersection": {"ratio": si.ratio, "faces": int(si.face_mask.sum()),
                                  "pairs": si.num_pairs,
                                  "template_ratio": quality.self_intersection_ratio(tv, f)},
            "flipped_faces": int(quality.flipped_faces(v, f, tv).sum()),
            "symmetrized": self.face_mirror is not None,
        }
        on = self.template.landmarks.faces >= 0
        if on.any():
            d = drift.landmark_drift(v, f, tv, self.template.landmarks.faces[on],
                                 self.template.landmarks.barycentric[on])
            m["landmark_drift"] = {k: d[k] for k in ("mean", "rms", "max", "mean_relative",
                                                     "max_relative")}
        metrics_s = time.perf_counter() - t0
        face_check_s = None
        if self.template.landmarks is not None:
            from hew.landmarks.mesh import face_check_or_reason

            # renders + MediaPipe, as every fit's metrics hold it; timed apart (its cost shows)
            t0 = time.perf_counter()
            m["face_check"] = face_check_or_reason(self.template, v)
            face_check_s = time.perf_counter() - t0
        m["final_losses"] = _final_losses(self.history)
        steps = max(self.timing["steps"], 1)
        m["timings"] = {
            "optimisation_seconds": self.elapsed,
            "iteration_ms": 1e3 * self.elapsed / max(self.step_index, 1),
            "guidance_ms_per_iteration": 1e3 * self.timing["guidance"] / steps,
            "engine_ms_per_iteration": 1e3 * self.timing["engine"] / steps,
            "split_synchronized": bool(cfg.profile or self.device.type == "cpu"),
            "export_seconds": export_s, "preview_seconds": preview_s,
            "metrics_seconds": metrics_s, "face_check_seconds": face_check_s,
        }
        m["device"] = str(self.device)
        outputs.write_config(out, cfg.to_dict())
        outputs.write_metrics(out, m)
        return m


def _with_texture_size(cfg: GenerateConfig, source: torch.Tensor | None) -> GenerateConfig:
    """``cfg`` with ``texture_size`` set: as given, else the side of the ``source`` albedo map
    ([T, T, 3], the avatar an edit or texture run starts from), else DEFAULT_TEXTURE_SIZE."""
    if cfg.texture_size is not None:
        return cfg
    size = DEFAULT_TEXTURE_SIZE if source is None else int(max(source.shape[:2]))
    return dataclasses.replace(cfg, texture_size=size)


def _final_losses(history: list[dict], window: int = 50) -> dict:
    """Per stage, the mean of each loss term over the last ``window`` steps of that stage."""
    out: dict = {}
    for stage in ("geometry", "texture"):
        rows = [r for r in history if r.get("stage") == stage][-window:]
        if rows:
            keys = [k for k in rows[-1] if k not in ("stage", "t")]
            out[stage] = {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}
            out[stage]["steps_averaged"] = len(rows)
    return out
