"""The ``hew`` command line. Each command registers itself in ``COMMANDS`` through
``_command``; its handler imports what it needs lazily so ``hew --help`` stays fast."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from hew.evaluate.report import (
    EVAL_JSON_DOC,
    _face_check_text,
    evaluate_mesh,
    format_eval_table,
)

COMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], str]] = {}


def _command(name: str, help_text: str):
    def register(add_arguments: Callable[[argparse.ArgumentParser], None]):
        COMMANDS[name] = (add_arguments, help_text)
        return add_arguments

    return register


@_command("eval", "Measure a mesh: self-intersection, quality against a template, CLIP score.")
def _add_eval(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EVAL_JSON_DOC
    p.add_argument("mesh", help="mesh file (.obj, .ply, .off, .glb, .stl, or a template .npz)")
    p.add_argument(
        "--template",
        help="template name (e.g. makehuman) or file with the same topology: adds flipped "
        "faces, area change, template aspect ratio and landmark drift",
    )
    p.add_argument("--prompt", help="text to score rendered views against (needs --clip)")
    p.add_argument(
        "--clip",
        metavar="MODEL",
        help="CLIP weights: a local directory (save_pretrained) or a hub id already in the "
        "local Hugging Face cache, e.g. openai/clip-vit-base-patch32",
    )
    p.add_argument("--views", type=int, default=20, help="views for the CLIP score (20)")
    p.add_argument("--resolution", type=int, default=512, help="render size for CLIP (512)")
    p.add_argument("--device", help="cpu or cuda (default: cuda when present)")
    p.add_argument("--json", action="store_true", help="print JSON (keys below)")
    p.set_defaults(run=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    import json

    report = evaluate_mesh(
        args.mesh, args.template, args.prompt, args.clip, args.views, args.resolution,
        args.device,
    )
    print(json.dumps(report, indent=2) if args.json else format_eval_table(report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from hew import __version__

    parser = argparse.ArgumentParser(
        prog="hew", description="Animatable 3D head avatars by deforming a template mesh."
    )
    parser.add_argument("--version", action="version", version=f"hew {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (add_arguments, help_text) in COMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if getattr(args, "uses_warp", True):  # hew view runs no kernel: skip Warp's import
            import hew.device  # noqa: F401  (sets Warp's log level before any kernel module loads)
        if args.command is None:
            parser.print_help()
            return 2
        try:
            return int(args.run(args) or 0)
        except (ValueError, FileNotFoundError, RuntimeError) as exc:
            # Errors hew raises on bad input carry a message meant for the user: no traceback.
            print(f"hew {args.command}: error: {exc}", file=sys.stderr)
            return 1
    except KeyboardInterrupt:
        # Ctrl-C: what could be saved was saved where it was interrupted (generate: a
        # checkpoint); a finished run in --out is left as it was. 130 = 128 + SIGINT.
        print("\nhew: interrupted", file=sys.stderr)
        return 130


@_command("template", "List the built-in templates, or export one with all its attributes.")
def _add_template(p: argparse.ArgumentParser) -> None:
    p.add_argument("template", nargs="?", help="built-in name (see --list) or a template file "
                   "(FLAME .pkl, .npz, .obj, .ply, .off, .glb)")  # fmt: skip
    p.add_argument("--list", action="store_true", help="list the built-in templates")
    p.add_argument(
        "--out",
        help="output .obj (+ .mtl, texture PNG) or .glb (morph targets, skin); "
        "<stem>.landmarks.json and <stem>.parts.json are written beside it",
    )
    p.add_argument("--landmark-embedding", help="FLAME: MediaPipe landmark embedding .npz")
    p.set_defaults(run=_run_template)


def _run_template(args: argparse.Namespace) -> int:
    from hew.run.template import run_template

    for line in run_template(args.template, list_all=args.list, out=args.out,
                             landmark_embedding=args.landmark_embedding):
        print(line)
    return 0


# ---- hew fit / hew demo ---------------------------------------------------------------------


def _add_fit_options(p: argparse.ArgumentParser, steps: int) -> None:
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true", help="overwrite a finished run in --out")
    p.add_argument("--steps", type=int, default=steps, help=f"optimisation steps ({steps})")
    p.add_argument("--mode", default="jw", choices=["jw", "s", "j", "displacement"],
                   help="deformation: H = W J (jw, default), isotropic S, J only, or the "
                   "vertex-displacement baseline")
    p.add_argument("--resolution", type=int, default=128, help="render size (128)")
    p.add_argument("--views-per-step", type=int, default=4, help="cameras per step (4)")
    p.add_argument("--lr-j", type=float, default=0.003, help="Adam lr of J (0.003)")
    p.add_argument("--lr-w", type=float, default=0.005, help="Adam lr of W or S (0.005)")
    for name, default, text in (
        ("silhouette", 1.0, "silhouette"), ("normal", 0.5, "normal image"),
        ("depth", 0.0, "depth"), ("contour", 0.0, "evolving contour (L_op)"),
        ("symmetry", 0.0, "symmetry"), ("chamfer", 0.0, "3D chamfer (mesh targets)"),
        ("penetration", 1.0, "penetration (surfaces near at rest, e.g. closed lips, keep "
         "their side; 0: off)"),
    ):
        p.add_argument(f"--{name}", type=float, default=default,
                       help=f"weight of the {text} term ({default:g})")
    p.add_argument("--landmark", type=float, default=None,
                   help="weight of the landmark term L_lmk (default: hew.fit's "
                   "DEFAULT_LANDMARK_WEIGHT towards the target's landmarks, detected or "
                   "--target-landmarks; 0 without any)")
    p.add_argument("--no-detect-landmarks", action="store_true",
                   help="do not detect the target's landmarks (MediaPipe): align a mesh by "
                   "moments + ICP, images by their masks and up/front")
    p.add_argument("--landmark-2d", type=float, default=None,
                   help="weight of the image target's 2D landmark term (default: "
                   "hew.fit.image_landmarks.DEFAULT_IMAGE_LANDMARK_WEIGHT; 0: off)")
    p.add_argument("--symmetrize", action="store_true",
                   help="project J, W and centroids onto their mirror-symmetric part each step")
    p.add_argument("--no-turntable", action="store_true", help="skip turntable.gif")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", help="cpu or cuda (default: cuda when present)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _fit_config(args: argparse.Namespace):
    from hew.fit.loop import FitConfig

    settings = {
        "steps": args.steps, "views_per_step": args.views_per_step,
        "resolution": args.resolution, "seed": args.seed, "device": args.device,
        "detect_landmarks": not args.no_detect_landmarks,
        "deformation.mode": args.mode, "deformation.lr_j": args.lr_j,
        "deformation.lr_w": args.lr_w, "deformation.symmetrize": args.symmetrize,
        "reference.silhouette": args.silhouette, "reference.normal": args.normal,
        "reference.depth": args.depth, "reference.chamfer": args.chamfer,
        "regularizers.landmark": args.landmark, "regularizers.contour": args.contour,
        "regularizers.symmetry": args.symmetry, "regularizers.penetration": args.penetration,
    }
    if args.landmark_2d is not None:
        settings["regularizers.landmark_2d"] = args.landmark_2d
    return FitConfig.from_dict(settings)


def _face_check_rows(metrics: dict) -> list[str]:
    """The summary line of a run's face check (fit and text runs alike), or none."""
    if metrics.get("face_check") is None:
        return []
    return [f"face check         {_face_check_text(metrics['face_check'])}"]


def _print_fit_summary(metrics: dict, out: str) -> None:
    rows = []
    si = metrics.get("self_intersection", {})
    rows.append(f"self-intersection  {100 * si.get('ratio', 0):.2f} %")
    c = metrics.get("chamfer")
    if c:
        rows.append(f"chamfer / height   {100 * c['relative']:.3f} %  (template: "
                    f"{100 * c['template_relative']:.3f} %)")
        rows.append(f"normal consistency {metrics['normal_consistency']:.4f}")
    if "silhouette_iou" in metrics:
        rows.append(f"silhouette IoU     {metrics['silhouette_iou']:.4f}")
    e = metrics.get("landmark_error")
    if e:
        rows.append(f"landmark error     {100 * e['mean_relative']:.2f} % of the head height "
                    f"(template: {100 * e['template_mean_relative']:.2f} %)")
    rows += _face_check_rows(metrics)
    t = metrics.get("timings", {})
    if "total_seconds" in t:
        rows.append(f"wall time          {t['total_seconds']:.1f} s")
    print("\n".join(rows))
    print(f"wrote {out}/avatar.obj, avatar.glb, landmarks.json, metrics.json, preview.png, ...")
    from hew.fit.outputs import fit_warnings

    for warning in fit_warnings(metrics):
        print(f"hew: warning: {warning}", file=sys.stderr)


@_command("fit", "Fit the template to a target mesh (any topology) or to posed images.")
def _add_fit(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--target", metavar="MESH", help="target mesh (.obj, .ply, .off, .stl, .glb)")
    src.add_argument("--target-images", metavar="DIR",
                     help="directory with cameras.json and masks (README.md: 'Fitting')")
    p.add_argument("--template", default="makehuman", help="template name or file (makehuman)")
    p.add_argument("--target-landmarks", metavar="JSON",
                   help='{"ids": [MediaPipe ids], "positions": [[x, y, z], ...]} in the '
                   "target's frame: landmark alignment, and L_lmk's reference with --landmark")
    p.add_argument("--no-align", action="store_true",
                   help="the target is already in the template's frame")
    _add_fit_options(p, 300)
    p.set_defaults(run=_run_fit)


def _run_fit(args: argparse.Namespace) -> int:
    import warp as wp

    from hew.fit.api import run_fit

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    metrics = run_fit(args.out, _fit_config(args), template=args.template, target=args.target,
                      target_images=args.target_images, target_landmarks=args.target_landmarks,
                      align=not args.no_align, turntable=not args.no_turntable,
                      force=args.force, progress=not args.quiet)
    _print_fit_summary(metrics, args.out)
    return 0


@_command("demo", "Offline demo: fit the built-in head to a built-in character (no downloads).")
def _add_demo(p: argparse.ArgumentParser) -> None:
    _add_fit_options(p, 150)
    # Not symmetrized by default, though the character is symmetric: the projection of J and
    # W onto their symmetric part left the landmark error at 1.179 % and the chamfer at 0.328 %,
    # against 1.072 % and 0.219 % without (docs/benchmarks.md, the demo's landmark error).
    p.add_argument("--no-symmetrize", dest="symmetrize", action="store_false",
                   help="do not symmetrize (the default; --symmetrize turns it on)")
    p.set_defaults(run=_run_demo, symmetrize=False)


def _run_demo(args: argparse.Namespace) -> int:
    import warp as wp

    from hew.run.demo import run_demo

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    metrics = run_demo(args.out, _fit_config(args), progress=not args.quiet, force=args.force,
                       turntable=not args.no_turntable)
    _print_fit_summary(metrics, args.out)
    return 0


# ---- hew generate / hew edit / hew texture ---------------------------------------------------


def _add_generate_options(p: argparse.ArgumentParser) -> None:
    """Options shared by generate, edit and texture; each overrides the config (file or
    preset) only when given."""
    p.add_argument("--out", help="output directory (default: avatars/<prompt> for generate, "
                   "AVATAR_DIR_edit_<parts> / AVATAR_DIR_texture_<parts> for edit / texture)")
    p.add_argument("--config", metavar="YAML", help="a config file (GenerateConfig fields)")
    p.add_argument("--preset", help="defaults: paper (20,000 steps), quick (3,000), edit, texture")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config setting (YAML value; dotted keys reach the "
                   "components: deformation.X, cameras.X, regularizers.X, sds_config.X, "
                   "models.X), e.g. --set deformation.lr_j=0.02 "
                   "--set sds_config.guidance_scale=50 (earlier flat names, lr_j=0.02, too)")
    p.add_argument("--steps", type=int, help="iterations")
    p.add_argument("--mode", choices=["jw", "s", "j", "displacement"],
                   help="deformation: H = W J (jw), isotropic S, J only, vertex displacement")
    p.add_argument("--resolution", type=int, help="render size (512)")
    p.add_argument("--views-per-step", type=int, help="cameras per iteration (1)")
    p.add_argument("--texture-size", type=int,
                   help="albedo map size (generate: 1024; edit, texture: the source avatar's)")
    p.add_argument("--negative-prompt", help="negative prompt")
    p.add_argument("--seed", type=int)
    p.add_argument("--preview-every", type=int, help="preview grid every N steps")
    p.add_argument("--checkpoint-every", type=int, help="checkpoint every N steps")
    p.add_argument("--sd-model", help="Stable Diffusion 1.5-family model: hub id or directory")
    p.add_argument("--vae", help="VAE: hub id or directory ('none': the base model's)")
    p.add_argument("--controlnet", help="ControlNetMediaPipeFace: hub id or directory")
    p.add_argument("--device", help="cpu or cuda (default: cuda when present)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its "
                   "newest checkpoint, with its own settings: --steps, learning rates and loss "
                   "weights (--set deformation.lr_j=...), preview / checkpoint cadence, "
                   "--no-turntable and --device may change; the rest is refused")
    p.add_argument("--force", action="store_true", help="overwrite a finished run in --out")
    p.add_argument("--no-turntable", action="store_true", help="skip turntable.gif")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _generate_config(args: argparse.Namespace, preset: str, out: str, **fixed):
    from hew.generate.config import GenerateConfig, saved_config
    from hew.run.settings import merge_settings

    flags = {"steps": args.steps, "deformation.mode": args.mode, "resolution": args.resolution,
             "views_per_step": args.views_per_step, "texture_size": args.texture_size,
             "negative_prompt": args.negative_prompt, "seed": args.seed,
             "preview_every": args.preview_every, "checkpoint_every": args.checkpoint_every,
             "device": args.device}
    flags = {k: v for k, v in flags.items() if v is not None}
    if args.no_turntable:
        flags["turntable"] = False
    flags.update(fixed)
    for key, value in (("base", args.sd_model), ("vae", args.vae),
                       ("controlnet", args.controlnet)):
        if value is not None:
            flags[f"models.{key}"] = None if value.lower() == "none" and key != "base" else value
    flags = GenerateConfig.nested(flags)
    if args.resume:
        # A resumed run starts from its own settings; what is given here changes them (and
        # the pipeline refuses what may not change in a run under way).
        if args.preset:
            flags["preset"] = args.preset
        changes = merge_settings(GenerateConfig.read_yaml(args.config), flags) \
            if args.config else flags
        cfg = saved_config(out, **changes)
    elif args.config:
        if args.preset:
            flags["preset"] = args.preset
        cfg = GenerateConfig.from_yaml(args.config, **flags)
    else:
        cfg = GenerateConfig.from_preset(args.preset or preset, **flags)
    return cfg.with_overrides(args.overrides) if args.overrides else cfg


def _print_generate_summary(metrics: dict, out) -> None:
    si = metrics["self_intersection"]
    rows = [f"self-intersection  {100 * si['ratio']:.2f} %  (template "
            f"{100 * si['template_ratio']:.2f} %)"]
    d = metrics.get("landmark_drift")
    if d:
        rows.append(f"landmark drift     {100 * d['mean_relative']:.2f} % of the bounding-box "
                    "diagonal (mean)")
    rows += _face_check_rows(metrics)
    t = metrics["timings"]
    rows.append(f"iterations         {metrics['steps']}  ({t['iteration_ms']:.1f} ms each: "
                f"guidance {t['guidance_ms_per_iteration']:.1f}, engine "
                f"{t['engine_ms_per_iteration']:.1f})")
    print("\n".join(rows))
    print(f"wrote {out}/avatar.obj, avatar.glb, albedo.png, landmarks.json, metrics.json, "
          "previews/, ...")


def _default_out(base: str, suffix: str) -> str:
    from hew.generate.api import _slug

    return f"{base.rstrip('/')}_{_slug(suffix)}"


@_command("generate", "Text to avatar: deform the template into PROMPT's head and paint it.")
def _add_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("prompt", nargs="?", help='what to make, e.g. "a goblin" (omit with --resume)')
    p.add_argument("--template", help="template name or file (makehuman)")
    p.add_argument("--parts", help="only deform (and paint) these parts, e.g. nose,ears")
    _add_generate_options(p)
    p.set_defaults(run=_run_generate)


def _run_generate(args: argparse.Namespace) -> int:
    from hew.generate.api import _slug, generate

    fixed = {"template": args.template} if args.template else {}
    if args.parts:
        fixed["parts"] = args.parts
    if args.prompt:
        fixed["prompt"] = args.prompt
    if not args.prompt and not args.resume:
        raise ValueError('give a prompt, e.g. hew generate "a goblin" --out goblin')
    out = args.out or f"avatars/{_slug(args.prompt or 'avatar')}"
    cfg = _generate_config(args, "paper", out, **fixed)
    metrics = generate(args.prompt, out, cfg, resume=args.resume, force=args.force,
                       progress=not args.quiet)
    _print_generate_summary(metrics, out)
    return 0


@_command("edit", "Local geometry edit: re-optimise H only on the chosen parts of an avatar.")
def _add_edit(p: argparse.ArgumentParser) -> None:
    p.add_argument("avatar", metavar="AVATAR_DIR", help="a directory written by hew generate")
    p.add_argument("--prompt", required=True, help="the edit, e.g. \"a goblin with a long nose\"")
    p.add_argument("--parts", required=True, help="comma-separated parts, e.g. nose,ears")
    _add_generate_options(p)
    p.set_defaults(run=_run_edit)


def _run_edit(args: argparse.Namespace) -> int:
    from hew.generate.api import edit

    out = args.out or _default_out(args.avatar, "edit " + args.parts)
    cfg = _generate_config(args, "edit", out)
    metrics = edit(args.avatar, args.prompt, args.parts, out, cfg, resume=args.resume,
                   force=args.force, progress=not args.quiet)
    _print_generate_summary(metrics, out)
    return 0


@_command("texture", "Texture only: repaint an avatar's albedo map (optionally in some parts).")
def _add_texture(p: argparse.ArgumentParser) -> None:
    p.add_argument("avatar", metavar="AVATAR_DIR", help="a directory written by hew generate")
    p.add_argument("--prompt", required=True, help="what the texture should show")
    p.add_argument("--parts", help="only repaint these parts' texels, e.g. lips,eyes")
    p.add_argument("--from-scratch", action="store_true",
                   help="start from a grey map instead of the avatar's albedo")
    _add_generate_options(p)
    p.set_defaults(run=_run_texture)


def _run_texture(args: argparse.Namespace) -> int:
    from hew.generate.api import retexture

    out = args.out or _default_out(args.avatar, "texture " + (args.parts or "all"))
    cfg = _generate_config(args, "texture", out)
    metrics = retexture(args.avatar, args.prompt, out, cfg, parts=args.parts,
                        from_scratch=args.from_scratch, resume=args.resume, force=args.force,
                        progress=not args.quiet)
    _print_generate_summary(metrics, out)
    return 0


# ---- hew batch -------------------------------------------------------------------------------


@_command("batch", "Many runs at once on Ray: a jobs file of generate / fit / edit / texture.")
def _add_batch(p: argparse.ArgumentParser) -> None:
    p.add_argument("jobs", metavar="JOBS",
                   help="a .yaml list, .csv (header: kind,name,OPTION,...) or .jsonl of jobs, "
                   "each {kind: generate|fit|edit|texture, name: FOLDER, OPTION: VALUE, ...} "
                   "with the single command's options (true for a flag)")
    p.add_argument("--out", required=True, help="folder of the runs (DIR/<name>), logs/ and "
                   "summary.csv / summary.json")
    p.add_argument("--address", help="an existing Ray cluster (default: start a local one)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local cluster (jobs at once "
                   "without GPUs; default: this machine's, at most 8)")
    p.add_argument("--jobs-per-gpu", type=int, default=1, help="jobs sharing a GPU (1)")
    p.add_argument("--retries", type=int, default=1,
                   help="more attempts for a job whose worker crashed (1); a bad input is "
                   "reported at once")
    p.add_argument("--force", action="store_true", help="rerun finished jobs too")
    p.add_argument("--ray-temp-dir", help="Ray's session folder (default: Ray's, /tmp/ray)")
    p.add_argument("--quiet", action="store_true", help="no bar for the whole batch (the "
                   "per-job state lines stay)")
    p.set_defaults(run=_run_batch)


def _run_batch(args: argparse.Namespace) -> int:
    from hew.batch import main_batch

    return main_batch(args)


# ---- hew animate -----------------------------------------------------------------------------


ANIMATE_FILES_DOC = """\
Curves files:
- Live Link Face CSV: a ``Timecode`` column ``HH:MM:SS:FF.mmm`` (FF the frame of the second,
  .mmm its fraction), ``BlendShapeCount``, the 52 names capitalised (``EyeBlinkLeft``), then
  ``HeadYaw, HeadPitch, HeadRoll`` and the eyes' yaw / pitch / roll, normalised as the app
  writes them (-1..1 for -180..180 degrees; read as radians times pi); the eyes' yaw and pitch
  turn the avatar's eyeballs (then the eyeLook weights only move the lids; roll is ignored).
  The timecode's frame rate is the largest FF + 1 rounded up to a standard rate (24, 25, 30,
  48, 50, 60, 120); a take that never crosses a second needs ``--fps``.
- Plain CSV: a header of ARKit names as ``ARKIT_BLENDSHAPES`` spells them, optionally ``time``
  (seconds), ``headYaw, headPitch, headRoll`` and ``leftEyeYaw, leftEyePitch, rightEyeYaw,
  rightEyePitch``; without ``time``, ``--fps`` is required.
- JSON: ``{"fps": 30, "times": [...], "frames": [{"jawOpen": 0.4, "headYaw": 0.1, ...}, ...]}``
  (``fps`` or ``times``; names a frame leaves out are 0).
- Names not known are refused, as are cells that are not finite numbers, with the file, line
  (or frame) and column. ARKit weights run 0..1: values outside are clamped, with one warning
  saying how many, where the first was and the extremes (trackers overshoot by small amounts).
- Head angles are radians (Live Link's once read), rotations about the avatar's own axes (+y
  up, +x its left, +z the way the face looks; right-handed): yaw about y, pitch about x, roll
  about z, applied as R = R_y(yaw) R_x(pitch) R_z(roll) at the head joint, the jaw following.
- ``--fps`` replaces the file's times with a uniform grid at that rate.
"""


ANIMATE_VIDEO_DOC = """\
Video (--video FILE.mp4 or a folder of images, sorted by name; a folder needs --fps):
MediaPipe's face mesh per frame (video mode), the head pose from the forehead, nose and
eye-corner landmarks against the avatar's own (and, less, every other landmark with the
frame's expression removed), the 52 weights per frame by bounded least squares against the
avatar's blendshapes at its landmarks (its landmarks.json, or the <stem>.landmarks.json
beside a GLB), smoothed (Savitzky-Golay, --smooth seconds; the head angles over at least
0.5 s). The neutral
face is the avatar's own render; for a person's face give a frame where it rests
(--neutral-frame). weights.csv reads back with --curves. Notes: hew.capture.
"""


@_command("animate", "Animate an avatar from ARKit curves or a video of a face: a GLB "
          "animation, MP4, GIF and CSV.")
def _add_animate(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = ANIMATE_FILES_DOC + "\n" + ANIMATE_VIDEO_DOC
    p.add_argument("avatar", metavar="AVATAR",
                   help="a run folder with avatar.glb (hew fit, demo, generate) or a GLB hew "
                   "wrote (hew template makehuman --out head.glb)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--curves", metavar="FILE",
                        help="Live Link Face CSV, or a plain CSV / JSON of ARKit weights per "
                        "frame")
    source.add_argument("--video", metavar="FILE_OR_DIR",
                        help="a video of a face (.mp4, ...) or a folder of its frames")
    p.add_argument("--side-by-side", action="store_true",
                   help="--video: the source frames left of the renders in the MP4 and GIF")
    p.add_argument("--fov", type=float, default=40.0,
                   help="--video: the camera's vertical field of view, degrees (40; 0: none)")
    p.add_argument("--neutral-frame", type=int, metavar="K",
                   help="--video: frame K (from 0) shows the face at rest")
    p.add_argument("--smooth", type=float, default=0.15, metavar="SECONDS",
                   help="--video: the weights' smoothing window (0.15 s; the head angles' "
                   "at least 0.5 s; 0: none)")
    p.add_argument("--fps", type=float, help="frame rate (replaces the file's times)")
    p.add_argument("--out", help="output folder (default: AVATAR's folder + _animate_<curves>)")
    p.add_argument("--force", action="store_true",
                   help="replace a finished animation in --out (the whole folder)")
    p.add_argument("--resolution", type=int, default=256, help="video size (256)")
    p.add_argument("--no-video", action="store_true", help="only the GLB and weights.csv")
    p.add_argument("--device", help="cpu or cuda (renders; default: cuda when present)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_animate)


def _run_animate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hew.animate import run_animate

    avatar = Path(args.avatar)
    base = str(avatar if avatar.is_dir() else avatar.with_suffix(""))
    out = args.out or _default_out(base, "animate " + Path(args.curves or args.video).stem)
    m = run_animate(avatar, out, curves=args.curves, video=args.video, fps=args.fps,
                    fov=args.fov, neutral_frame=args.neutral_frame, smooth=args.smooth,
                    side_by_side=args.side_by_side, resolution=args.resolution,
                    write_video=not args.no_video, force=args.force, device=args.device,
                    progress=not args.quiet,
                    warn=lambda message: print(f"hew: warning: {message}", file=sys.stderr))
    print(f"{m['frames']} frames at {m['fps']:g} fps ({m['duration_seconds']:.2f} s); wrote "
          f"{out}/{', '.join(m['files'])}, metrics.json")
    return 0


# ---- hew bench -------------------------------------------------------------------------------

BENCH_JSON_DOC = """\
The step timed is hew generate's geometry step (hew.generate.AvatarPipeline's
GeometryIteration: render, condition, SDS term, landmark and contour terms, backward, Adam,
symmetry), the SDS gradient replaced by a fixed random image-space gradient (no model runs);
captured as CUDA graphs on CUDA, eager on the CPU. Times in milliseconds, medians over
--repeats.

JSON keys (schema "hew.bench/2"):
  schema        "hew.bench/2"
  device        {name, alias, warp, torch}
  mesh          {template, vertices, faces, components}
  config        the settings run (hew.bench.BenchConfig fields)
  hew           {iteration, solver, captured, setup_ms, step_ms (synchronised before and
                after), host_ms (time to issue one step, not waiting for the device),
                throughput_ms (steps back to back, synchronised once), busy_ms (GPU busy
                time per step; null without CUDA), poisson_rel_residual, loss {sds,
                landmark, contour, total} (the first step)}
  fit_step      {ms, captured, views, resolution, solver}: one step of what hew fit runs
                (hew.fit.fit_step_iteration's GeometryIteration, the fit's default terms;
                its engine replayed as CUDA graphs where captured is true)
  reference     null (--no-reference) or {rasterizer, rasterizer_note (null, or why
                nvdiffrast was not used), solver, setup_ms, factor_ms, iteration_ms, loss}
  comparison    null or {speedup (reference iteration_ms / hew step_ms),
                vertices_max_abs_diff, vertices_max_rel_diff (over the mesh size),
                grad_w_rel_diff (|g_hew - g_ref| / |g_ref| of d loss / d W), loss_rel_diff
                (|total_hew - total_ref| / the sum of |term_ref|), same_rasterizer}
  goals         {host_ms_max 1.5, host_ms_met} (null: not measured here, i.e. not CUDA)
"""


@_command("bench", "Time hew generate's geometry step (and hew fit's), beside a "
          "TextDeformer-style reference.")
def _add_bench(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = BENCH_JSON_DOC
    p.add_argument("--device", help="cuda or cpu (default: cuda when present)")
    p.add_argument("--json", action="store_true", help="print JSON (keys below)")
    p.add_argument("--out", metavar="FILE", help="also write the JSON report to FILE")
    p.add_argument("--quick", action="store_true",
                   help="small images, few repeats (the default on CPU)")
    p.add_argument("--template", default="makehuman", help="template name or file (makehuman)")
    p.add_argument("--views", type=int, help="views rendered per iteration (4)")
    p.add_argument("--resolution", type=int, help="image size (512; quick: 96)")
    p.add_argument("--repeats", type=int, help="timed repeats (50; quick: 3)")
    p.add_argument("--warmup", type=int, help="untimed iterations first (3; quick: 1)")
    p.add_argument("--no-reference", action="store_true", help="time hew only")
    p.add_argument("--no-nvdiffrast", action="store_true",
                   help="reference rasterizes with hew's torch ops even when nvdiffrast imports")
    p.add_argument("--seed", type=int, help="seed of W's noise and the guidance gradient (0)")
    p.set_defaults(run=_run_bench)


def _run_bench(args: argparse.Namespace) -> int:
    import json

    from hew.bench.report import bench_command, format_table

    settings = {"template": args.template, "views": args.views, "resolution": args.resolution,
                "repeats": args.repeats, "warmup": args.warmup, "seed": args.seed,
                "reference": not args.no_reference, "nvdiffrast": not args.no_nvdiffrast}
    report = bench_command(args.device, settings, quick=args.quick, out=args.out,
                           log=lambda line: print(line, file=sys.stderr, flush=True))
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0


# ---- hew view -------------------------------------------------------------------------------


@_command("view", "Look at runs or meshes side by side in the browser (viser), blendshapes live.")
def _add_view(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", metavar="DIR_OR_MESH",
                   help="run folders (hew demo / fit / generate --out; a running one refreshes), "
                   "hew batch --out folders (every finished job) or mesh files (.glb with "
                   "morph targets, .obj, .ply, ...)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (127.0.0.1: this machine only; 0.0.0.0 shares it)")
    p.add_argument("--port", type=int, default=8080, help="port (8080)")
    p.set_defaults(run=_run_view, uses_warp=False)


def _run_view(args: argparse.Namespace) -> int:
    from hew.view import serve

    return serve(args.sources, host=args.host, port=args.port)


if __name__ == "__main__":
    sys.exit(main())
