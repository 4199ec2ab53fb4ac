"""``hew animate``: drive an avatar's ARKit blendshapes and head joint from curves over time.

A :class:`Curves` is what any source of animation yields: the 52 ARKit weights per frame
``[T, 52]`` (in ``ARKIT_BLENDSHAPES`` order), the frame times in seconds, the frame rate, and
optionally the head's yaw, pitch and roll per frame. Readers here make one from a file
(:func:`read_curves`): Live Link Face's CSV export, or a plain CSV / JSON of weights; a
capture from a video can yield one the same way and go through :func:`animate` unchanged.

The file rules are ``hew.cli.ANIMATE_FILES_DOC`` (``hew animate --help`` prints them).
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import re
import time
from pathlib import Path

import numpy as np

from hew.errors import HewError
from hew.templates.makehuman import ARKIT_BLENDSHAPES

__all__ = [
    "AnimateError",
    "Curves",
    "read_curves",
    "write_weights_csv",
    "write_weights_json",
    "head_quaternions",
    "posed_vertices",
    "posed_accessories",
    "load_avatar_glb",
    "render_frames",
    "animate",
    "run_animate",
]

HEAD_ANGLES = ("headYaw", "headPitch", "headRoll")
# Eye angles (radians; yaw positive towards the subject's left, pitch positive down, as the head's)
# that turn the avatar's eye accessories; Live Link Face writes them capitalised (LeftEyeYaw).
EYE_ANGLES = ("leftEyeYaw", "leftEyePitch", "rightEyeYaw", "rightEyePitch")
LIVE_LINK_EYES = tuple(f"{side}Eye{a}" for side in ("Left", "Right")
                       for a in ("Yaw", "Pitch", "Roll"))
TIMECODE_RATES = (24, 25, 30, 48, 50, 60, 120)
_TIMECODE = re.compile(r"^(\d+):(\d\d):(\d\d)[:;](\d+(?:\.\d+)?)$")


class AnimateError(HewError, ValueError):
    """A curves file or an avatar that cannot be animated (the message names the file, the
    line or frame, the column and what to do)."""


@dataclasses.dataclass
class Curves:
    """``weights [T, 52]`` (ARKIT_BLENDSHAPES order, in [0, 1]), ``times [T]`` seconds from 0
    (strictly increasing), ``fps`` (the rate the video is rendered at), ``head [T, 3]`` yaw,
    pitch, roll in radians or None; ``warnings`` says what reading changed (clamping);
    ``eyes [T, 4]`` the eye angles (``EYE_ANGLES``, radians) or None."""

    weights: np.ndarray
    times: np.ndarray
    fps: float
    head: np.ndarray | None = None
    source: str = ""
    warnings: list[str] = dataclasses.field(default_factory=list)
    eyes: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.weights = np.asarray(self.weights, np.float64)
        self.times = np.asarray(self.times, np.float64)
        t = len(self.times)
        if self.weights.shape != (t, len(ARKIT_BLENDSHAPES)) or t == 0:
            raise AnimateError(f"curves must be [T, {len(ARKIT_BLENDSHAPES)}] weights with T >= 1 "
                               f"times, got {list(self.weights.shape)} and {t}")
        if self.head is not None:
            self.head = np.asarray(self.head, np.float64).reshape(t, 3)
        if self.eyes is not None:
            self.eyes = np.asarray(self.eyes, np.float64).reshape(t, 4)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise AnimateError(f"the frame rate must be a positive number, got {self.fps}")

    @property
    def names(self) -> list[str]:
        return list(ARKIT_BLENDSHAPES)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Weights [52] and head angles [3] (or None) at time ``t``, linear between frames."""
        w = np.array([np.interp(t, self.times, c) for c in self.weights.T])
        h = None if self.head is None else np.array([np.interp(t, self.times, c)
                                                    for c in self.head.T])
        return w, h

    def eyes_at(self, t: float) -> np.ndarray | None:
        """Eye angles [4] (``EYE_ANGLES``) at time ``t``, linear between frames, or None."""
        if self.eyes is None:
            return None
        return np.array([np.interp(t, self.times, c) for c in self.eyes.T])


# ----------------------------------------------------------------------------------------------
# Reading


def _number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise AnimateError(f"{where}: {text.strip()!r} is not a finite number")
    return value


def _uniform_fps(times: np.ndarray) -> float:
    if len(times) < 2:
        raise AnimateError("one frame has no frame rate: pass --fps")
    return round(1.0 / float(np.median(np.diff(times))), 6)


def _finish(path: Path, weights: np.ndarray, times: np.ndarray | None, head, fps: float | None,
            where, eyes: np.ndarray | None = None) -> Curves:
    """Clamp the weights (one warning), settle the times and the frame rate."""
    warnings = []
    bad = (weights < 0) | (weights > 1)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        out = weights[bad]
        warnings.append(f"{path}: {int(bad.sum())} weights outside 0..1 (from {out.min():.4g} "
                        f"to {out.max():.4g}; the first at {where(int(row), int(col))}) were "
                        "clamped to 0..1")
        weights = np.clip(weights, 0.0, 1.0)
    if fps is not None:
        times = np.arange(len(weights)) / float(fps)
    elif times is None:
        raise AnimateError(f"{path} gives no times: pass --fps")
    else:
        times = times - times[0]
        steps = np.diff(times)
        if np.any(steps <= 0):
            k = int(np.argmax(steps <= 0)) + 1
            raise AnimateError(f"{path}: {where(k, None)}: the time does not increase from the "
                               "frame before; sort the frames or pass --fps")
        fps = _uniform_fps(times)
    return Curves(weights, times, float(fps), head, source=str(path), warnings=warnings,
                  eyes=eyes)


def _timecode_seconds(rows: list[tuple[int, str]], path: Path, column: str,
                      fps: float | None) -> np.ndarray | None:
    parsed = []
    for line, text in rows:
        m = _TIMECODE.match(text.strip())
        if m is None:
            raise AnimateError(f"{path}:{line}: column {column}: {text!r} is not a timecode "
                               "HH:MM:SS:FF.mmm")
        h, mi, s, f = m.groups()
        parsed.append((int(h) * 3600 + int(mi) * 60 + int(s), float(f)))
    if fps is not None:
        return None
    seconds = {s for s, _ in parsed}
    if len(seconds) < 2:
        raise AnimateError(f"{path}: the take never crosses a second, so its timecode's frame "
                           "rate is unknown: pass --fps")
    top = max(int(f) for _, f in parsed) + 1
    rate = next((r for r in TIMECODE_RATES if r >= top), None)
    if rate is None:
        raise AnimateError(f"{path}: column {column}: frame numbers reach {top - 1}, beyond "
                           f"any timecode rate ({TIMECODE_RATES[-1]}): pass --fps")
    return np.array([s + f / rate for s, f in parsed])


# Live Link Face writes its head and eye angles normalised, -1..1 for -180..180 degrees: Epic's
# ARKit face support (Unreal Engine, AppleARKitFaceSupport, ToBlendShapeMap) sets each as the
# tracked rotator's degrees / 180 ("Map the -180..180 range to -1..1"); curves hold radians.
LIVE_LINK_ANGLE_SCALE = math.pi


def _read_csv(path: Path, fps: float | None) -> Curves:
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise AnimateError(f"{path} is empty: give a CSV with a header of ARKit names")
    header = [h.strip() for h in rows[0]]
    body = [(k + 2, r) for k, r in enumerate(rows[1:]) if any(c.strip() for c in r)]
    if not body:
        raise AnimateError(f"{path} has a header but no frames")
    live_link = "timecode" in [h.lower() for h in header]
    arkit = {n.lower(): k for k, n in enumerate(ARKIT_BLENDSHAPES)}
    heads = {n.lower(): k for k, n in enumerate(HEAD_ANGLES)}
    eye_keys = {n.lower(): k for k, n in enumerate(EYE_ANGLES)}
    ignored = {"blendshapecount", *(e.lower() for e in LIVE_LINK_EYES if e.lower() not in
                                    eye_keys)} if live_link else set()
    time_name = "timecode" if live_link else "time"
    columns, time_col = {}, None
    for c, name in enumerate(header):
        key = name.lower()
        # Live Link capitalises the names; a plain file spells them as ARKIT_BLENDSHAPES does
        known = (key in arkit and (live_link or name == ARKIT_BLENDSHAPES[arkit[key]])) or (
            key in heads and (live_link or name == HEAD_ANGLES[heads[key]])) or (
            key in eye_keys and (live_link or name == EYE_ANGLES[eye_keys[key]]))
        if key == time_name:
            time_col = c
        elif known:
            if key in columns:
                raise AnimateError(f"{path}:1: column {c + 1} ({name}) repeats a name")
            columns[key] = c
        elif key not in ignored:
            hint = (f"did you mean {ARKIT_BLENDSHAPES[arkit[key]]}?" if key in arkit else
                    f"the columns are time, the ARKit names ({ARKIT_BLENDSHAPES[0]}, ...) and "
                    f"{', '.join(HEAD_ANGLES)}, {', '.join(EYE_ANGLES)}")
            raise AnimateError(f"{path}:1: column {c + 1}: unknown name {name!r}; {hint}")
    weights = np.zeros((len(body), len(ARKIT_BLENDSHAPES)))
    head = np.zeros((len(body), 3)) if any(k in columns for k in heads) else None
    eyes = np.zeros((len(body), 4)) if any(k in columns for k in eye_keys) else None
    for r, (line, row) in enumerate(body):
        if len(row) != len(header):
            raise AnimateError(f"{path}:{line}: {len(row)} cells, the header has {len(header)}")
        for key, c in columns.items():
            value = _number(row[c], f"{path}:{line}: column {c + 1} ({header[c]})")
            if key in arkit:
                weights[r, arkit[key]] = value
            elif key in eye_keys:
                eyes[r, eye_keys[key]] = value
            else:
                head[r, heads[key]] = value
    for angles in (head, eyes) if live_link else ():
        if angles is not None:  # Live Link's -1..1 to radians
            angles *= LIVE_LINK_ANGLE_SCALE
    times = None
    if time_col is not None:
        where = [(line, row[time_col]) for line, row in body]
        if live_link:
            times = _timecode_seconds(where, path, header[time_col], fps)
        else:
            times = np.array([_number(t, f"{path}:{line}: column {time_col + 1} (time)")
                              for line, t in where])

    def where_of(r: int, k: int | None) -> str:
        line = body[r][0]
        if k is None:
            return f"line {line}"
        name = ARKIT_BLENDSHAPES[k]
        return f"line {line}, column {columns[name.lower()] + 1} ({header[columns[name.lower()]]})"

    return _finish(path, weights, times, head, fps, where_of, eyes)


def _read_json(path: Path, fps: float | None) -> Curves:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise AnimateError(f"{path}:{exc.lineno}: not JSON ({exc.msg})") from exc
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list) or not frames:
        raise AnimateError(f'{path}: expected {{"fps": 30, "frames": [{{"jawOpen": 0.5, ...}}, '
                           "...]} with at least one frame")
    arkit = {n: k for k, n in enumerate(ARKIT_BLENDSHAPES)}
    weights = np.zeros((len(frames), len(ARKIT_BLENDSHAPES)))
    head = None
    for r, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise AnimateError(f"{path}: frames[{r}] must be an object of name: weight")
        for name, value in frame.items():
            where = f"{path}: frames[{r}].{name}"
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise AnimateError(f"{where}: {value!r} is not a number")
            value = _number(repr(value), where)
            if name in arkit:
                weights[r, arkit[name]] = value
            elif name in HEAD_ANGLES:
                head = np.zeros((len(frames), 3)) if head is None else head
                head[r, HEAD_ANGLES.index(name)] = value
            else:
                raise AnimateError(f"{where}: unknown name {name!r}; use the ARKit names "
                                   f"({ARKIT_BLENDSHAPES[0]}, ...) and {', '.join(HEAD_ANGLES)}")
    times = data.get("times")
    if times is not None:
        if not isinstance(times, list) or len(times) != len(frames):
            raise AnimateError(f"{path}: times must be a list of {len(frames)} numbers, one a "
                               "frame")
        times = np.array([_number(repr(t), f"{path}: times[{k}]") for k, t in enumerate(times)])
    file_fps = data.get("fps")
    if fps is None and times is None and file_fps is not None:
        fps = _number(repr(file_fps), f"{path}: fps")
    return _finish(path, weights, times, head, fps,
                   lambda r, k: f"frames[{r}]" + ("" if k is None else f".{ARKIT_BLENDSHAPES[k]}"))


def read_curves(path: str | Path, fps: float | None = None) -> Curves:
    """Curves from a Live Link Face CSV, a plain CSV or a JSON file (rules in the module
    notes); ``fps`` replaces the file's times with a uniform grid."""
    from hew.mesh.io import input_file

    path = input_file(path, "curves file")
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise AnimateError(f"--fps must be a positive number, got {fps}")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _read_json(path, fps)
    if suffix in (".csv", ".txt"):
        return _read_csv(path, fps)
    raise AnimateError(f"{path}: give a .csv (Live Link Face or plain) or a .json curves file")


def write_weights_csv(curves: Curves, path: str | Path) -> Path:
    """A plain CSV of ``curves`` (``time``, the 52 names, the head angles when present) that
    :func:`read_curves` reads back exactly (shortest round-trip float formatting), and the eye
    angles when present."""
    path = Path(path)
    names = ["time", *ARKIT_BLENDSHAPES, *(HEAD_ANGLES if curves.head is not None else ()),
             *(EYE_ANGLES if curves.eyes is not None else ())]
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(names)
        for k in range(len(curves.times)):
            row = [curves.times[k], *curves.weights[k]]
            row += [] if curves.head is None else list(curves.head[k])
            row += [] if curves.eyes is None else list(curves.eyes[k])
            out.writerow([repr(float(x)) for x in row])
    return path


def write_weights_json(curves: Curves, path: str | Path) -> Path:
    """The JSON form of ``curves`` (times, fps and one object of weights per frame)."""
    frames = []
    for k in range(len(curves.times)):
        frame = dict(zip(ARKIT_BLENDSHAPES, curves.weights[k].tolist(), strict=True))
        if curves.head is not None:
            frame.update(zip(HEAD_ANGLES, curves.head[k].tolist(), strict=True))
        frames.append(frame)
    Path(path).write_text(json.dumps({"fps": curves.fps, "times": curves.times.tolist(),
                                      "frames": frames}))
    return Path(path)


# ----------------------------------------------------------------------------------------------
# Posing


def _rotation_matrices(head: np.ndarray) -> np.ndarray:
    """[T, 3, 3] = R_y(yaw) R_x(pitch) R_z(roll) of ``head [T, 3]`` radians."""
    y, p, r = (head[:, k] for k in range(3))
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    o, z = np.ones_like(y), np.zeros_like(y)
    ry = np.stack([cy, z, sy, z, o, z, -sy, z, cy], -1).reshape(-1, 3, 3)
    rx = np.stack([o, z, z, z, cp, -sp, z, sp, cp], -1).reshape(-1, 3, 3)
    rz = np.stack([cr, -sr, z, sr, cr, z, z, z, o], -1).reshape(-1, 3, 3)
    return ry @ rx @ rz


def head_quaternions(head: np.ndarray) -> np.ndarray:
    """Unit quaternions [T, 4] (x, y, z, w: glTF's order) of yaw, pitch, roll ``head [T, 3]``,
    the same rotation as the renders use; consecutive ones kept on the same side (q ~ -q) so
    linear keys interpolate the short way."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(_rotation_matrices(np.asarray(head, np.float64))).as_quat()
    for k in range(1, len(q)):
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    return q


def posed_vertices(avatar, weights: np.ndarray, head: np.ndarray | None = None,
                   joint: str = "head") -> np.ndarray:
    """Vertices [V, 3] of ``avatar`` with ARKit ``weights [52]`` (ARKIT_BLENDSHAPES order; shapes
    the avatar lacks are skipped) and the head turned by ``head [3]`` (yaw, pitch, roll) about
    ``joint`` through linear-blend skinning: ``joint`` and the joints below it turn, the rest
    stay, as a glTF viewer plays the exported animation."""
    v = avatar.vertices.copy()
    for name, w in zip(ARKIT_BLENDSHAPES, np.asarray(weights, np.float64), strict=True):
        if w != 0.0 and name in avatar.blendshapes:
            v += w * avatar.blendshapes[name]
    if head is None or not np.any(head):
        return v
    skin = avatar.skin
    if skin is None or joint not in skin.joint_names:
        raise AnimateError(f"the avatar has no {joint!r} joint to turn the head with; animate "
                           "without head angles")
    j0 = skin.joint_names.index(joint)
    turned = np.zeros(len(skin.joint_names), bool)
    for j in range(len(skin.joint_names)):  # parents come first
        turned[j] = j == j0 or (skin.parents[j] >= 0 and turned[skin.parents[j]])
    rot = _rotation_matrices(np.asarray(head, np.float64)[None])[0]
    pivot = skin.joint_positions[j0]
    moved = (v - pivot) @ rot.T + pivot
    share = (skin.vertex_weights * turned[skin.vertex_joints]).sum(1, keepdims=True)
    return v + share * (moved - v)


def posed_accessories(avatar, weights: np.ndarray, head: np.ndarray | None = None,
                      eyes: np.ndarray | None = None, joint: str = "head") -> list[np.ndarray]:
    """Vertices [N_i, 3] of each of the avatar's accessories (eyes, teeth, tongue) with ARKit
    ``weights [52]`` (eyeLook turns the eyes unless ``eyes [4]`` gives their angles, jawOpen
    the lower teeth and tongue) and the head turned by ``head [3]`` about ``joint``, which
    carries them whole (they hang from the head joint in the GLB)."""
    from hew.templates.accessories import pose_accessories

    named = dict(zip(ARKIT_BLENDSHAPES, np.asarray(weights, np.float64).tolist(), strict=True))
    posed = pose_accessories(avatar.accessories, named, eyes)
    if head is None or not np.any(head) or not posed:
        return posed
    skin = avatar.skin
    if skin is None or joint not in skin.joint_names:
        raise AnimateError(f"the avatar has no {joint!r} joint to turn the head with; animate "
                           "without head angles")
    rot = _rotation_matrices(np.asarray(head, np.float64)[None])[0]
    pivot = skin.joint_positions[skin.joint_names.index(joint)]
    return [(p - pivot) @ rot.T + pivot for p in posed]


# ----------------------------------------------------------------------------------------------
# The avatar, the renders, the run


def load_avatar_glb(avatar: str | Path):
    """The avatar of a run folder (its ``avatar.glb``) or a GLB hew wrote, as a HeadTemplate
    with its blendshapes and skin (``hew.mesh.io.read_glb_template``)."""
    from hew.mesh.io import ExportError, read_glb_template

    path = Path(avatar).expanduser()
    if path.is_dir():
        if not (path / "avatar.glb").exists():
            raise AnimateError(f"{path} holds no avatar.glb: give the folder of a hew fit, demo "
                               "or generate run, or a GLB hew wrote")
        path = path / "avatar.glb"
    try:
        template = read_glb_template(path)
    except ExportError as exc:
        raise AnimateError(str(exc)) from exc
    if not template.blendshapes:
        raise AnimateError(f"{path} has no morph targets: animate an avatar with its blendshapes")
    return template


def render_frames(avatar, curves: Curves, resolution: int = 256, azimuth: float = 20.0,
                  device=None, progress: bool = False):
    """Yield [H, W, 3] uint8 renders of ``avatar`` at ``curves.fps`` over its duration (weights
    and head angles interpolated at each video frame), from one camera framing the neutral
    head at ``azimuth`` degrees; textured when the avatar has a texture; its accessories (eyes,
    teeth) drawn posed with it."""
    from hew.run.outputs import framing_cameras, progress_bar, shaded_views
    from hew.templates.accessories import display_parts

    count = int(math.floor(curves.times[-1] * curves.fps + 1e-6)) + 1
    tex = avatar.material.texture if avatar.uv is not None else None
    bar = progress_bar(count, progress, "render")
    batch = 8  # frames per render call: one camera a pose, the same camera
    for start in range(0, count, batch):
        ks = range(start, min(start + batch, count))
        poses = np.stack([posed_vertices(avatar, *curves.at(k / curves.fps)) for k in ks])
        parts = None
        if avatar.accessories:  # each part [B, N, 3]: one pose a frame
            posed = [posed_accessories(avatar, *curves.at(k / curves.fps),
                                       curves.eyes_at(k / curves.fps)) for k in ks]
            parts = display_parts(avatar.accessories,
                                  [np.stack(p) for p in zip(*posed, strict=True)])
        cams = framing_cameras(avatar.vertices, [azimuth] * len(ks), device=device)
        images = shaded_views(poses, avatar.faces, cams, resolution, uv=avatar.uv,
                              uv_faces=avatar.uv_faces, texture=tex, accessories=parts)
        if bar is not None:
            bar.update(len(ks))
        yield from np.round(255 * images).astype(np.uint8)
    if bar is not None:
        bar.close()


def animate(avatar: str | Path, curves: Curves, out: str | Path, *, resolution: int = 256,
            video: bool = True, force: bool = False, device=None,
            progress: bool = False, beside=None, extra: dict | None = None) -> dict:
    """Write a run into ``out`` (staged beside it and renamed into place when complete,
    ``hew.run.outputs.RunFolder``): ``animation.glb`` (the avatar with a glTF animation of its
    morph weights and head joint), ``weights.csv`` (``curves`` as read), with ``video``
    ``animation.mp4`` (H.264 through imageio-ffmpeg's ffmpeg) and ``animation.gif``, and
    ``metrics.json`` (what was written, frame counts, timings, warnings). Refuses a finished
    run in ``out`` unless ``force``. ``beside``: an iterator of source frames [H, W, 3] uint8
    (one a curves frame, ``hew.capture.read_video``'s) shown left of the renders in the MP4 and
    GIF; ``extra``: more entries for ``metrics.json`` (a capture's). Returns the metrics dict."""
    from hew.mesh.io import GlbAnimation, write_glb
    from hew.run.outputs import RunFolder, write_metrics

    started = time.perf_counter()
    inputs = [avatar, curves.source or None]
    head_model = load_avatar_glb(avatar)
    names = [n for n in ARKIT_BLENDSHAPES if n in head_model.blendshapes]
    lacking = [n for k, n in enumerate(ARKIT_BLENDSHAPES)
               if n not in head_model.blendshapes and np.any(curves.weights[:, k])]
    warnings = list(curves.warnings)
    if lacking:
        warnings.append(f"the avatar lacks the blendshapes {lacking}: their curves are ignored")
    rotations = None if curves.head is None else head_quaternions(curves.head)
    if rotations is not None and (head_model.skin is None
                                  or "head" not in head_model.skin.joint_names):
        raise AnimateError("the curves turn the head but the avatar has no 'head' joint")
    columns = [ARKIT_BLENDSHAPES.index(n) for n in names]
    anim = GlbAnimation(curves.times, names, curves.weights[:, columns], rotations,
                        name=Path(curves.source).stem or "curves", eyes=curves.eyes)
    with RunFolder(out, "animation", force=force, inputs=inputs, error=AnimateError) as run:
        folder = run.path
        write_glb(head_model, folder / "animation.glb", animation=anim)
        write_weights_csv(curves, folder / "weights.csv")
        written = ["animation.glb", "weights.csv"]
        frames = 0
        resolution += resolution % 2  # H.264 in yuv420p needs an even size
        if video:
            frames = _write_video(head_model, curves, folder, resolution, device, progress,
                                  beside)
            written += ["animation.mp4", "animation.gif"]
        metrics = {"source": curves.source, "frames": len(curves.times), "fps": curves.fps,
                   "duration_seconds": float(curves.times[-1]), "video_frames": frames,
                   "blendshapes": len(names), "head_rotation": curves.head is not None,
                   "resolution": resolution if video else None, "files": written,
                   "warnings": warnings,
                   "timings": {"total_seconds": time.perf_counter() - started}, **(extra or {})}
        write_metrics(folder, metrics)
    return metrics


def _side_by_side(source: np.ndarray, image: np.ndarray) -> np.ndarray:
    """``source`` [H, W, 3] scaled to ``image``'s height (an even width), left of ``image``."""
    from PIL import Image

    size = image.shape[0]
    width = max(2, int(round(source.shape[1] * size / source.shape[0] / 2)) * 2)
    scaled = np.asarray(Image.fromarray(np.ascontiguousarray(source[..., :3])).resize(
        (width, size), Image.BILINEAR))
    return np.concatenate([scaled, image], axis=1)


def _write_video(avatar, curves: Curves, folder: Path, resolution: int, device,
                 progress: bool, beside=None) -> int:
    """``animation.mp4`` and ``animation.gif`` of the rendered frames (with ``beside``'s frames
    left of them); returns their count."""
    import imageio_ffmpeg
    from PIL import Image

    images = render_frames(avatar, curves, resolution, device=device, progress=progress)
    width = resolution
    if beside is not None:
        beside = iter(beside)
        first = next(beside, None)
        if first is None:
            raise AnimateError("the source video gave no frames to show beside the renders")
        sources = itertools.chain([first], beside)
        images = (_side_by_side(next(sources, first), image) for image in images)
        width = _side_by_side(first, np.zeros((resolution, resolution, 3), np.uint8)).shape[1]
    # macro_block_size=1: the size as asked, not rounded up to 16
    writer = imageio_ffmpeg.write_frames(str(folder / "animation.mp4"), (width, resolution),
                                         fps=curves.fps, codec="libx264",
                                         pix_fmt_out="yuv420p", macro_block_size=1,
                                         output_params=["-crf", "18"])
    writer.send(None)
    gif = []
    try:
        for image in images:
            writer.send(np.ascontiguousarray(image))
            gif.append(Image.fromarray(image))
    finally:
        writer.close()
    gif[0].save(folder / "animation.gif", save_all=True, append_images=gif[1:],
                duration=max(int(round(1000 / curves.fps)), 20), loop=0)
    return len(gif)


def run_animate(avatar: str | Path, out: str | Path, *, curves: str | Path | None = None,
                video: str | Path | None = None, fps: float | None = None,
                fov: float | None = 40.0, neutral_frame: int | None = None,
                smooth: float = 0.15, side_by_side: bool = False,
                resolution: int = 256, write_video: bool = True, force: bool = False,
                device=None, progress: bool = False,
                warn=None) -> dict:
    """``hew animate`` as one function: ``avatar`` (a run folder or a GLB) driven by a
    ``curves`` file (:func:`read_curves`) or a face ``video`` (``hew.capture.capture``: ``fov``
    vertical degrees, 0 or None for none; ``neutral_frame``; ``smooth`` seconds, 0 for none;
    ``side_by_side`` shows its frames
    beside the renders), written into ``out`` by :func:`animate`. ``out`` is checked before any
    work. ``warn(message)`` gets each warning as soon as it is known (the curves' before the
    render). Returns the metrics dict."""
    from hew.run.outputs import check_output_dir

    if (curves is None) == (video is None):
        raise AnimateError("give one source: --curves FILE or --video FILE")
    if curves is not None and (side_by_side or neutral_frame is not None):
        raise AnimateError("--side-by-side and --neutral-frame go with --video, not --curves")
    check_output_dir(out, force, "animation", AnimateError,
                     inputs=[avatar, curves or video])  # before any work
    warn = warn or (lambda _message: None)
    beside, extra = None, None
    if video is not None:
        from hew.capture import capture, read_video

        timings: dict = {}
        got = capture(avatar, video, fps, fov=fov or None, neutral_frame=neutral_frame,
                      smooth_seconds=smooth, progress=progress, timings=timings)
        beside = read_video(video, got.fps)[0] if side_by_side else None
        frames = max(timings["frames"], 1)
        analysis = timings["detect_seconds"] + timings["solve_seconds"]
        extra = {"capture": {**timings, "fov": fov, "neutral_frame": neutral_frame,
                             "smooth_seconds": smooth,
                             "analysis_fps": frames / analysis if analysis > 0 else None}}
    else:
        got = read_curves(curves, fps=fps)
    for message in got.warnings:
        warn(message)
    m = animate(avatar, got, out, resolution=resolution, video=write_video, force=force,
                device=device, progress=progress, beside=beside, extra=extra)
    for message in m["warnings"][len(got.warnings):]:
        warn(message)
    return m
