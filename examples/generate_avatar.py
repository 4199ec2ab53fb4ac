"""Text to avatar through the Python API (what ``hew generate``, ``hew edit`` and ``hew texture``
do), for users who script rather than type.

    python examples/generate_avatar.py "a goblin" --out goblin/              # paper settings
    python examples/generate_avatar.py "a goblin" --out goblin/ --quick      # 3,000 iterations
    python examples/generate_avatar.py "a goblin" --out goblin/ --edit-parts nose,ears \\
        --edit-prompt "a goblin with a long crooked nose and pointed ears"

Weights: Stable Diffusion 1.5-family components, read from local copies only (see README,
"Text to avatar"): set HEW_SD_MODEL, HEW_SD_VAE, HEW_CONTROLNET to their directories, or pass
--sd-model / --vae / --controlnet. Without them the script stops at once with a message saying
what to fetch, having written nothing.

Steps: load the template (MakeHuman head: UVs, landmarks, parts, mirror map, blendshapes, rig),
build the guidance (SDS with ControlNetMediaPipeFace), optimise the vector field H = W J and the
albedo map, export the avatar (OBJ/MTL/albedo, GLB with the transferred morph targets,
landmarks, metrics, previews); optionally edit parts of it and repaint a region.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hew import generate as pipeline
from hew.templates import get_template


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("prompt")
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true", help="3,000 iterations instead of 20,000")
    ap.add_argument("--steps", type=int, help="iterations (overrides the preset)")
    ap.add_argument("--template", default="makehuman")
    ap.add_argument("--sd-model")
    ap.add_argument("--vae")
    ap.add_argument("--controlnet")
    ap.add_argument("--edit-parts", help="then edit these parts, e.g. nose,ears")
    ap.add_argument("--edit-prompt", help="the prompt of that edit (default: the prompt)")
    ap.add_argument("--paint-parts", help="then repaint these parts' texture, e.g. lips")
    ap.add_argument("--paint-prompt", help="the prompt of that repaint (default: the prompt)")
    ap.add_argument("--device")
    args = ap.parse_args()

    # 1. Settings: a preset, then what to change (any GenerateConfig setting; its components as
    #    mappings, e.g. deformation={"lr_j": 0.02}, cameras={"fov_range": [35, 45]}; YAML files
    #    work too: pipeline.GenerateConfig.from_yaml("run.yaml")).
    models = {k: v for k, v in (("base", args.sd_model), ("vae", args.vae),
                                ("controlnet", args.controlnet)) if v}
    overrides = {"prompt": args.prompt, "template": args.template, "models": models,
                 "device": args.device}
    steps = {"steps": args.steps} if args.steps else {}
    overrides.update(steps)
    config = pipeline.GenerateConfig.from_preset("quick" if args.quick else "paper", **overrides)

    # 2. The guidance first: if the weights are missing this raises GuidanceUnavailable, whose
    #    message says what to download and where to point hew, before anything is written.
    guidance = pipeline.load_guidance(config)

    # 3. The template and the optimisation (geometry steps, then geometry and texture steps
    #    interleaved), with previews, checkpoints (resume=True continues one) and exports.
    template = get_template(config.template)
    generator = pipeline.AvatarPipeline(template, guidance, config)
    metrics = generator.run(args.out)
    print(json.dumps({k: metrics[k] for k in ("self_intersection", "landmark_drift",
                                              "timings")}, indent=2))

    # 4. A local geometry edit: H re-optimised only on the chosen parts' faces.
    if args.edit_parts:
        out = Path(args.out).with_name(Path(args.out).name + "_edit")
        prompt = args.edit_prompt or args.prompt
        edit_config = pipeline.GenerateConfig.from_preset("edit", models=models,
                                                          device=args.device, **steps)
        m = pipeline.edit(args.out, prompt, args.edit_parts, out, edit_config,
                          guidance=_with_prompt(guidance, prompt))
        print(f"edit: {out} (self-intersection {100 * m['self_intersection']['ratio']:.2f} %)")

    # 5. A texture-only edit in a region (the geometry stays exactly as it is).
    if args.paint_parts:
        out = Path(args.out).with_name(Path(args.out).name + "_paint")
        prompt = args.paint_prompt or args.prompt
        paint_config = pipeline.GenerateConfig.from_preset("texture", models=models,
                                                           device=args.device, **steps)
        pipeline.retexture(args.out, prompt, out, paint_config, parts=args.paint_parts,
                           guidance=_with_prompt(guidance, prompt))
        print(f"texture: {out}")


def _with_prompt(guidance, prompt: str):
    """Reuse the loaded models for another prompt (the text embeddings are cached per text)."""
    guidance.set_prompt(prompt, guidance.negative_prompt or "")
    return guidance


if __name__ == "__main__":
    main()
