"""What a run leaves behind, shared by fitting (``hew.fit``) and generation (``hew.generate``):
the run folder (written beside ``--out`` and renamed into place when complete), the avatar files
(OBJ / MTL / albedo PNG, GLB with transferred morph targets, landmarks.json, parts.json),
config.yaml and metrics.json, uniformly shaded or textured preview renders, image grids, the
turntable GIF, atomic checkpoints, and the progress bar.

One mechanism for every command (:class:`RunFolder`): a run is written into ``<out>.partial``
beside ``out`` (the same filesystem), marked finished by ``hew_run.json`` written last, and then
renamed to ``out``, replacing an old run there only at that moment. So ``out`` is always absent,
an old finished run or the new finished run: an interrupted run never looks finished and never
costs the old one. :func:`check_output_dir` refuses, before any work, what cannot be written
(a file, an unwritable place, a non-empty folder hew did not write, an input among the outputs,
a finished run without ``force``). A generate run in progress keeps its checkpoints in
``<out>.partial/checkpoints``, where ``resume`` finds them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import socket
import threading
import time
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from hew.errors import HewError

__all__ = [
    "OutputError",
    "FINISHED_MARKER",
    "CHECKPOINT_DIR",
    "RunFolder",
    "partial_dir",
    "check_output_dir",
    "progress_bar",
    "format_terms",
    "json_safe",
    "avatar_template",
    "framing_cameras",
    "shaded_views",
    "image_grid",
    "render_turntable",
    "write_avatar",
    "write_config",
    "write_metrics",
    "save_checkpoint",
    "load_checkpoint",
]

FINISHED_MARKER = "hew_run.json"
"""A hew run's own file: {"schema": "hew.run/1", "status": "in progress" | "finished", ...};
status "finished" is written last, just before the folder is renamed into place."""
RUN_SCHEMA = "hew.run/1"
PARTIAL_SUFFIX = ".partial"
CHECKPOINT_DIR = "checkpoints"
"""Where a run in progress keeps its checkpoints (``step_*.pt``), inside its folder."""


class OutputError(HewError, ValueError):
    """An output directory that cannot be written as asked (a finished run without ``force``),
    or a checkpoint that cannot be read."""


def _absolute(out: str | Path) -> Path:
    # Symlinks resolved: the run is staged beside the real folder, on its filesystem.
    return Path(out).expanduser().resolve()


def partial_dir(out: str | Path) -> Path:
    """``<out>.partial``: where the run for ``out`` is written until it is complete (beside
    ``out``, so the final rename stays on one filesystem and is atomic)."""
    out = _absolute(out)
    return out.with_name(out.name + PARTIAL_SUFFIX)


def _replaced_dir(out: Path) -> Path:
    # The old run between the two renames of RunFolder.finish (for an instant).
    return out.with_name(f".{out.name}.replaced")


def _read_marker(folder: Path) -> dict | None:
    try:
        data = json.loads((folder / FINISHED_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("schema") == RUN_SCHEMA else None


def _run_status(folder: Path) -> str | None:
    """"finished", "in progress", or None when ``folder`` holds no hew run. A run written
    before hew_run.json existed is known by hew's own files: config.yaml, metrics.json,
    avatar.obj and avatar.glb (finished), or config.yaml and checkpoints/step_*.pt (a generate
    run in progress); config.yaml and metrics.json alone are common to many tools."""
    if (folder / FINISHED_MARKER).is_file():
        data = _read_marker(folder)
        if data is None:
            return None
        return "finished" if data.get("status") == "finished" else "in progress"
    if (folder / "config.yaml").is_file():
        if all((folder / name).is_file() for name in ("metrics.json", "avatar.obj",
                                                       "avatar.glb")):
            return "finished"
        if _checkpoints(folder):
            return "in progress"
    return None


def _live_writer(folder: Path) -> int | None:
    """The id of another process on this machine that is writing the run in ``folder`` now
    (its marker names it and it is alive), else None."""
    data = _read_marker(folder) or {}
    pid = data.get("pid")
    if data.get("status") == "finished" or not isinstance(pid, int) or pid == os.getpid() \
            or data.get("host") != socket.gethostname():
        return None
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # alive, another user's
    try:  # where the system says what runs under that id, a reused id is told apart
        if b"hew" not in Path(f"/proc/{pid}/cmdline").read_bytes():
            return None
    except OSError:
        pass
    return pid


def _checkpoints(folder: Path) -> list[Path]:
    return sorted((folder / CHECKPOINT_DIR).glob("step_*.pt"))


def _write_marker(folder: Path, what: str, status: str) -> None:
    from hew import __version__

    path = folder / FINISHED_MARKER
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"schema": RUN_SCHEMA, "status": status, "run": what,
                               "hew": __version__,
                               "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "host": socket.gethostname(), "pid": os.getpid()}, indent=2))
    os.replace(tmp, path)


def _remove_run(folder: Path) -> None:
    """Delete a folder hew wrote, its marker last: if this is interrupted, what is left is
    still recognised as hew's and removed next time."""
    for child in folder.iterdir():
        if child.name != FINISHED_MARKER:
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    (folder / FINISHED_MARKER).unlink(missing_ok=True)
    folder.rmdir()


@contextmanager
def _sigint_deferred():
    """Ctrl-C waits until the block is done (it then raises KeyboardInterrupt as usual): the
    renames that put a run in place happen all or not at all."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda *_: caught.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def _recover(out: Path) -> None:
    """Finish or undo a swap cut short between its two renames (a crash or a kill there)."""
    old = _replaced_dir(out)
    if not old.is_dir() or (_run_status(old) is None and any(old.iterdir())):
        return  # none, or not hew's: left alone
    if not out.exists():
        partial = partial_dir(out)
        done = partial.is_dir() and _run_status(partial) == "finished"
        os.rename(partial if done else old, out)
    if old.exists():
        _remove_run(old)


def _fail(error: type[Exception], message: str) -> None:
    raise error(message)


def check_output_dir(out: str | Path, force: bool, what: str = "run",
                     error: type[Exception] = OutputError, *, resume: bool = False,
                     inputs: Iterable[str | Path | None] = ()) -> Path:
    """Check, before any work, that a run can be written to ``out``; returns it as an absolute
    path. Raises ``error`` saying what to do when ``out`` is a file or lies in a place that
    cannot be written; is a non-empty folder hew did not write; holds a finished run (unless
    ``force``); when a run in progress waits in ``<out>.partial`` (unless ``resume`` or
    ``force``), or ``resume`` finds none; or when one of ``inputs`` (paths that exist; None is
    skipped) lies inside ``out``, which the run replaces. Creates nothing."""
    out = _absolute(out)
    partial = partial_dir(out)
    cwd = Path.cwd().resolve()
    if out == cwd or out in cwd.parents:
        _fail(error, f"--out {out} is the current folder or holds it: the run replaces its "
                     "--out folder as a whole; give a folder of its own, e.g. --out "
                     f"{cwd / 'run'}")
    for item in inputs:
        if item is None or not Path(item).expanduser().exists():
            continue
        path = _absolute(item)
        for place in (out, partial):
            if path == place or place in path.parents:
                _fail(error, f"the input {path} lies in --out {out}, which this run replaces "
                             "as a whole: give another --out, or move the input out of it")
    if out.exists() and not out.is_dir():
        _fail(error, f"--out {out} is a file: --out names the folder a run is written into; "
                     "give a folder path")
    _recover(out)
    place = out.parent
    while not place.exists():
        place = place.parent
    if not place.is_dir():
        _fail(error, f"cannot create --out {out}: {place} is a file; give a folder path")
    if not os.access(place, os.W_OK | os.X_OK):
        _fail(error, f"cannot write --out {out}: {place} is not writable (permissions or a "
                     "read-only filesystem); give a folder in a writable place")
    if out.is_dir() and any(out.iterdir()):
        status = _run_status(out)
        if status is None:
            _fail(error, f"--out {out} is a folder that hew did not write (it is not empty and "
                         f"has no {FINISHED_MARKER}): hew replaces only its own runs; give a "
                         "new or empty folder")
        if not force:
            hint = (f"pass --resume --force to continue the run in {partial} and replace it"
                    if resume else "pass --force to replace it (the whole folder) or give "
                    "another --out")
            kind = "a finished" if status == "finished" else "an unfinished"
            _fail(error, f"--out {out} already holds {kind} {what}; {hint}")
    if partial.exists():
        if not partial.is_dir() or _run_status(partial) is None:
            _fail(error, f"{partial} is in the way: hew writes the run for --out {out} there "
                         "first, and did not write what is there; move it away")
        pid = _live_writer(partial)
        if pid is not None:
            _fail(error, f"another hew process (id {pid}) is writing the run for --out {out} "
                         f"in {partial} now: wait for it to finish, or stop it first")
        saved = _checkpoints(partial)
        if saved and not (resume or force):
            _fail(error, f"a {what} in progress for --out {out} waits in {partial} "
                         f"({saved[-1].name}); pass --resume to continue it or --force to "
                         "start over")
    if resume and not (partial.is_dir() and _checkpoints(partial)):
        _fail(error, f"nothing to resume for --out {out}: no run in progress ({partial}/"
                     f"{CHECKPOINT_DIR}/step_*.pt)")
    return out


class RunFolder:
    """The folder a run is written into: ``with RunFolder(out, ...) as run:`` write into
    ``run.path`` (``<out>.partial``); when the block ends normally the run is marked finished
    (``hew_run.json`` last) and renamed to ``out``, replacing what was there only then. When it
    ends with an exception the partial folder is kept if it holds checkpoints (``resume``
    continues it) and removed otherwise; ``out`` is left as it was.

    ``out``, ``force``, ``resume``, ``inputs`` and ``error`` as for :func:`check_output_dir`,
    which runs again here; ``resume`` reopens the partial folder as it is."""

    def __init__(self, out: str | Path, what: str = "run", *, force: bool = False,
                 resume: bool = False, inputs: Iterable[str | Path | None] = (),
                 error: type[Exception] = OutputError):
        self.what, self.force, self.resume, self.error = what, force, resume, error
        self.out = check_output_dir(out, force, what, error, resume=resume, inputs=inputs)
        self.path = partial_dir(self.out)
        self.finished = False

    def __enter__(self) -> RunFolder:
        if not self.resume:
            if self.path.exists():
                _remove_run(self.path)  # hew's (checked): left over, or started over (force)
            try:
                self.path.mkdir(parents=True)
            except OSError as exc:
                raise self.error(f"cannot write --out {self.out}: {self.path}: "
                                 f"{exc.strerror or exc}") from exc
        _write_marker(self.path, self.what, "in progress")  # names this process as its writer
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finish()
        elif self.path.is_dir() and not _checkpoints(self.path):
            _remove_run(self.path)

    def finish(self) -> Path:
        """Mark the run finished and rename it to ``out``; an old run there goes only now.
        Called when the ``with`` block ends normally."""
        out = self.out
        if self.finished:
            return out
        _recover(out)
        if out.is_dir() and any(out.iterdir()) and _run_status(out) is None:
            # written into while the run went on: keep both, say where the run is
            _write_marker(self.path, self.what, "finished")
            raise self.error(f"--out {out} was filled by something else during the run; the "
                             f"finished run is in {self.path}")
        old = _replaced_dir(out)
        with _sigint_deferred():
            _write_marker(self.path, self.what, "finished")
            if out.exists():
                os.rename(out, old)
            os.rename(self.path, out)
            self.finished = True
            if old.exists():
                _remove_run(old)
        return out


def progress_bar(total: int, enabled: bool, desc: str, initial: int = 0):
    """A tqdm bar counting iterations (it/s shown by tqdm), or None when disabled."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True)


def format_terms(terms: dict) -> str:
    """``"a=1.234 b=5.678e-05"``: loss terms for a progress bar or a message."""
    return " ".join(f"{k}={float(v):.4g}" for k, v in terms.items())


def json_safe(x):
    """``x`` with numpy scalars turned into Python numbers and non-finite floats into None (JSON
    has no NaN)."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# --------------------------------------------------------------------------------------------
# The avatar


def avatar_template(template, vertices: np.ndarray, name: str = "avatar",
                    blendshapes: bool = True, texture: np.ndarray | None = None):
    """The deformed avatar as a HeadTemplate: new vertices, blendshapes carried over by
    deformation transfer, skin joints moved with the surface (each joint by the skin-weighted
    mean displacement of its vertices), and ``texture`` [H, W, 3] (float in [0, 1] or uint8) as
    its albedo when given."""
    v = np.asarray(vertices, np.float64)
    shapes = None
    if blendshapes and template.blendshapes:
        from hew.templates import transfer_blendshapes

        shapes = transfer_blendshapes(template, v)
    avatar = template.with_vertices(v, name=name, blendshapes=shapes)
    if template.skin is not None:
        skin = template.skin
        disp = v - template.vertices
        nj = len(skin.joint_names)
        wsum = np.zeros(nj)
        moved = np.zeros((nj, 3))
        for k in range(skin.vertex_joints.shape[1]):
            np.add.at(wsum, skin.vertex_joints[:, k], skin.vertex_weights[:, k])
            np.add.at(moved, skin.vertex_joints[:, k], skin.vertex_weights[:, k, None] * disp)
        joints = skin.joint_positions + moved / np.maximum(wsum, 1e-12)[:, None]
        avatar.skin = dataclasses.replace(skin, joint_positions=joints)
    if texture is not None:
        avatar.material = dataclasses.replace(avatar.material, texture=np.asarray(texture),
                                              base_color=(1.0, 1.0, 1.0, 1.0))
    return avatar


def write_avatar(avatar, out: str | Path) -> list[Path]:
    """Write ``avatar.obj`` / ``avatar.mtl`` (and ``albedo.png`` when the avatar has a texture
    and UVs), ``accessories.obj`` / ``.mtl`` (its eyes, teeth and tongue, ``o eye_L`` ...),
    ``avatar.glb`` (morph targets, skin, texture, accessories), ``landmarks.json`` and
    ``parts.json`` (when the avatar has them) into ``out``. Returns the written paths."""
    from hew.mesh.io import write_glb, write_landmarks_json, write_obj, write_parts_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = list(write_obj(avatar, out / "avatar.obj", texture_name="albedo.png"))
    if avatar.accessories:  # a file of their own: avatar.obj keeps the template's vertices
        from hew.templates.accessories import write_accessories_obj

        written += write_accessories_obj(avatar.accessories, out / "accessories.obj")
    written.append(write_glb(avatar, out / "avatar.glb"))
    if avatar.landmarks is not None:
        written.append(write_landmarks_json(avatar, out / "landmarks.json"))
    if avatar.part_of_face is not None:
        written.append(write_parts_json(avatar, out / "parts.json"))
    return written


def write_config(out: str | Path, config: dict, name: str = "config.yaml") -> Path:
    """``config.yaml``: the settings of the run (plain types; tuples become lists)."""
    import yaml

    path = Path(out) / name
    path.write_text(yaml.safe_dump(json_safe(config), sort_keys=False))
    return path


def write_metrics(out: str | Path, metrics: dict) -> Path:
    """``metrics.json``, written atomically (the run's end is marked by :class:`RunFolder`)."""
    path = Path(out) / "metrics.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(metrics), indent=2))
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------
# Renders for previews


def framing_cameras(vertices: np.ndarray, azimuths: Sequence[float], elevation: float = 10.0,
                    fov: float = 30.0, device=None):
    """Orbit cameras at ``azimuths`` (degrees) that frame the bounding sphere of ``vertices``
    [V, 3] (+y up, the face along +z)."""
    from hew.render.cameras import orbit_cameras

    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    dist = 0.5 * float(np.linalg.norm(hi - lo)) / math.sin(math.radians(fov) * 0.5) * 1.05
    return orbit_cameras(np.asarray(azimuths, np.float64), elevation, dist, fov,
                         (0.5 * (lo + hi)).astype(np.float32), near=dist * 0.2, far=dist * 4,
                         device=device)


@torch.no_grad()
def shaded_views(vertices, faces, cameras, resolution: int, *, uv=None, uv_faces=None,
                 texture=None, background: float = 1.0, accessories=None) -> np.ndarray:
    """[B, H, W, 3] float32 renders of a mesh (``vertices`` [V, 3], or [B, V, 3]: one pose a
    camera) at ``cameras``: a uniform albedo, or ``texture`` [Ht, Wt, 3] through ``uv`` [U, 2]
    / ``uv_faces`` [F, 3] when given; lit from the camera's side and a little above.
    ``accessories``: ``(vertices [N, 3] or [B, N, 3], faces, colors [N, 3])`` parts (eyes,
    teeth; ``hew.templates.accessories.display_parts``) drawn with the head in their colours."""
    from hew import render

    if accessories:
        from hew.templates.accessories import display_mesh

        d = display_mesh(vertices, faces, list(accessories), uv=uv, uv_faces=uv_faces,
                         texture=texture)
        vertices, faces, uv, uv_faces, texture = (d[k] for k in ("vertices", "faces", "uv",
                                                                 "uv_faces", "texture"))

    dev = cameras.device
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32, device=dev)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int32, device=dev)
    light = torch.nn.functional.normalize(cameras.eye - v.mean(-2), dim=-1)  # [V,3] or [B,V,3]
    up = torch.tensor([0.0, 1.0, 0.0], device=dev)
    light = torch.nn.functional.normalize(light + 0.5 * up, dim=-1)
    kwargs: dict = {"mode": "lambertian", "albedo": 0.8}
    if texture is not None and uv is not None:
        tex = torch.as_tensor(np.asarray(texture), device=dev)
        tex = tex.float() / 255.0 if tex.dtype == torch.uint8 else tex.float()
        kwargs = {"mode": "textured", "tex": tex.contiguous(),
                  "uv": torch.as_tensor(np.asarray(uv), dtype=torch.float32, device=dev),
                  "uv_tri": torch.as_tensor(np.asarray(uv_faces), dtype=torch.int32, device=dev)}
    out = render.shade(v, f, cameras, resolution, light_dir=light, background=background,
                       **kwargs)
    return out["image"].clamp(0, 1).cpu().numpy()


def image_grid(rows: Sequence[np.ndarray]) -> np.ndarray:
    """One image [sum H, max W, 3] from rows of views, each [B, H, W, 3] (or [H, W, 3]);
    narrower rows are padded with white."""
    strips = []
    for r in rows:
        r = np.asarray(r, np.float32)
        strips.append(np.concatenate(list(r), axis=1) if r.ndim == 4 else r)
    width = max(s.shape[1] for s in strips)
    padded = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=1.0)
              for s in strips]
    return np.concatenate(padded, axis=0)


def render_turntable(vertices: np.ndarray, faces: np.ndarray, path: str | Path,
                     frames: int = 36, resolution: int = 256, fps: int = 12, *, uv=None,
                     uv_faces=None, texture=None, device=None, accessories=None) -> Path:
    """An animated GIF of the mesh turning once (uniform albedo, or ``texture`` through
    ``uv`` / ``uv_faces``; light from the camera side), written with Pillow; ``accessories`` as
    :func:`shaded_views` takes them."""
    from PIL import Image

    v = np.asarray(vertices, np.float64)
    az = np.linspace(0.0, 360.0, frames, endpoint=False)
    images = []
    for start in range(0, frames, 8):
        cams = framing_cameras(v, az[start:start + 8], device=device)
        images.append(shaded_views(v, faces, cams, resolution, uv=uv, uv_faces=uv_faces,
                                   texture=texture, accessories=accessories))
    frames_u8 = [Image.fromarray(np.round(255 * im).astype(np.uint8))
                 for im in np.concatenate(images)]
    frames_u8[0].save(path, save_all=True, append_images=frames_u8[1:],
                      duration=int(1000 / fps), loop=0)
    return Path(path)


# --------------------------------------------------------------------------------------------
# Checkpoints


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` (tensors, numbers, strings, lists, dicts) with ``torch.save``, through
    a temporary file replaced atomically: an interrupted write never leaves half a checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (tensors and plain data only:
    ``weights_only`` loading, nothing executed)."""
    path = Path(path)
    if not path.exists():
        raise OutputError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt or foreign file: say which
        raise OutputError(f"{path} is not a readable hew checkpoint ({exc})") from exc
