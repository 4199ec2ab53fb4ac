"""Cost of one text-to-avatar iteration (``hew.generate.AvatarPipeline.step``) with
SD 1.5-architecture UNet, ControlNet and VAE at random init (the arithmetic of Realistic Vision
5.1 + ControlNetMediaPipeFace; nothing is downloaded) on the built-in MakeHuman head.

    python bench/generate.py [--device cuda] [--variants eager channels_last compile]
    python bench/generate.py --size tiny --device cpu --steps 3 --warmup 1   # does it run

One geometry iteration = sample cameras -> Poisson solve (H = W J) -> render (normals or a
uniform albedo) -> the MediaPipe-face condition from the projected landmarks -> SDS (VAE encode
with gradient, ControlNet + UNet with classifier-free guidance, backward through the encoder)
-> the engine's backward (rasterizer, Poisson adjoint) with L_lmk and L_op (which renders the
contour reference) -> NaN check, Adam, symmetry. A texture iteration renders the fixed mesh
with the albedo map instead and steps the texture's Adam.

Columns (milliseconds, medians over ``--steps`` iterations after ``--warmup``):
  geo_ms / tex_ms     a geometry / texture iteration, synchronised only at its end (throughput)
  guidance_ms         the SDS call and its backward to the images (synchronised phases)
  engine_ms           everything else: cameras, solve, render, condition, regularizers, the
                      engine's backward, optimiser, symmetry (synchronised phases)
  20k_min             20,000 iterations at the default schedule (the first half geometry, then
                      geometry and texture alternating) in minutes
  *_pipelined_ms      iterations issued as ``run`` issues them (``step_async``: each one's
                      read-back a step late, so the host prepares the next step while the GPU
                      finishes this one): geometry only, and the alternating second half;
                      pipelined_20k_min is the default schedule at those rates
  geo_busy_ms         GPU busy time of a pipelined geometry step (torch.profiler; CUDA): close
                      to geo_pipelined_ms when the GPU is the limit, well below it when the host

Variants (SDSConfig options; the product's default on CUDA is compile + compile_vae +
channels_last + CUDA graphs + the VAE encoder's group norms on the NHWC view, the variant
"default" = compile_all_cl_graphs):
  default_no_gn    the defaults with the encoder's group norms left to Inductor's lowering
  eager            fp16, diffusers' SDPA attention, the VAE's attention as matmuls, no graphs
  channels_last    eager with channels_last weights and VAE input
  compile          torch.compile of UNet and ControlNet, no graphs; compile_cl: channels_last
  compile_all_cl   compile_cl and compile_vae (the VAE encoder's forward and backward)
  compile_reduce_overhead  torch.compile(mode="reduce-overhead") of UNet and ControlNet
  graphs           noise prediction and VAE encoder forward + backward replayed as CUDA
                   graphs, uncompiled; graphs_cl with channels_last
  compile_all_graphs     compile + compile_vae, the compiled functions captured as graphs;
                   compile_all_cl_graphs with channels_last
Every variant runs with cuDNN's autotuner on (SDSConfig.cudnn_benchmark, the default).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from generate_guidance import build_models, sync  # noqa: E402

from hew.bench.timing import device_busy_ms  # noqa: E402
from hew.generate.config import GenerateConfig  # noqa: E402
from hew.generate.loop import AvatarPipeline  # noqa: E402
from hew.guidance import SDSConfig, SDSGuidance  # noqa: E402
from hew.guidance.acceleration import GroupNormNHWC  # noqa: E402
from hew.guidance.weights import _import_diffusion_libraries  # noqa: E402
from hew.templates import get_template  # noqa: E402

_OFF = {"cuda_graphs": False, "compile": False, "compile_vae": False, "channels_last": False}
VARIANTS = {  # name: SDSConfig options
    "default": {},  # SDSConfig's defaults: on CUDA, compiled + graphed + channels_last
    # the defaults with the VAE encoder's group norms as Inductor lowers them (as of a470547)
    "default_no_gn": {"vae_group_norm_nhwc": False},
    "eager": _OFF,
    "channels_last": {**_OFF, "channels_last": True},
    "compile": {**_OFF, "compile": True},
    "compile_cl": {**_OFF, "compile": True, "channels_last": True},
    "compile_all_cl": {**_OFF, "compile": True, "compile_vae": True, "channels_last": True},
    "compile_reduce_overhead": _OFF,  # compiled below
    "graphs": {**_OFF, "cuda_graphs": True},
    "graphs_cl": {**_OFF, "cuda_graphs": True, "channels_last": True},
    "compile_all_graphs": {**_OFF, "cuda_graphs": True, "compile": True, "compile_vae": True},
    "compile_all_cl_graphs": {"cuda_graphs": True, "compile": True, "compile_vae": True,
                              "channels_last": True},
    # compile_all_cl_graphs with Inductor's channels-last layout forced on every graph
    "compile_all_cl_graphs_force": {"cuda_graphs": True, "compile": True, "compile_vae": True,
                                    "channels_last": True},
    # UNet and ControlNet channels_last, the VAE's weights and input left to Inductor
    "compile_all_graphs_vae_nchw": {"cuda_graphs": True, "compile": True, "compile_vae": True,
                                    "channels_last": True},
}

class _GraphStepGuidance:
    """The guidance with ``cudagraph_mark_step_begin`` before each call (the previous step's
    graph outputs are dead by then), keeping the attributes the pipeline reads."""

    def __init__(self, guidance):
        self.inner = guidance
        self.resolution = guidance.resolution
        self.generator = guidance.generator

    def __call__(self, *args, **kwargs):
        torch.compiler.cudagraph_mark_step_begin()
        return self.inner(*args, **kwargs)


def time_steps(pipe: AvatarPipeline, first_step: int, stride: int, count: int, device,
               profile: bool) -> dict:
    """Median ms of ``count`` iterations starting at ``first_step`` every ``stride`` steps;
    with ``profile`` the guidance / engine split of each."""
    pipe.config.profile = profile
    totals, guidance, engine = [], [], []
    for k in range(count):
        pipe.step_index = first_step + k * stride
        g0, e0 = pipe.timing["guidance"], pipe.timing["engine"]
        sync(device)
        t = time.perf_counter()
        pipe.step()
        sync(device)
        totals.append(1e3 * (time.perf_counter() - t))
        guidance.append(1e3 * (pipe.timing["guidance"] - g0))
        engine.append(1e3 * (pipe.timing["engine"] - e0))
    out = {"ms": statistics.median(totals)}
    if profile:
        out.update(guidance_ms=statistics.median(guidance), engine_ms=statistics.median(engine))
    return out


def time_pipelined(pipe: AvatarPipeline, first_step: int, count: int, device) -> float:
    """ms per iteration of ``count`` consecutive iterations from ``first_step`` as ``run``
    issues them (``step_async``: each step's read-back one step late), synchronised once."""
    pipe.config.profile = False
    pipe.step_index = first_step
    sync(device)
    t = time.perf_counter()
    for _ in range(count):
        pipe.step_async()
    pipe.flush()
    sync(device)
    return 1e3 * (time.perf_counter() - t) / count


def reset_modules(unet, controlnet, vae) -> None:
    """Undo what an earlier variant's SDSGuidance did to the shared modules in place
    (channels_last weights, fused q/k/v, NHWC group norms), so each variant starts from the
    same modules."""
    for m in (unet, controlnet, vae):
        m.to(memory_format=torch.contiguous_format)
        if getattr(m, "original_attn_processors", None) is not None:
            m.unfuse_qkv_projections()
            m.original_attn_processors = None  # hew's _fuse_qkv fuses again when asked to
        for sub in m.modules():
            if type(sub) is GroupNormNHWC:
                sub.__class__ = torch.nn.GroupNorm


def measure(variant: str, parts, template, args, device, dtype) -> dict:
    unet, controlnet, vae, scheduler, dim = parts
    options = VARIANTS[variant]
    reset_modules(unet, controlnet, vae)
    torch._dynamo.reset()
    if device.type == "cuda":
        torch._inductor.config.force_layout_optimization = variant.endswith("_force")
    sds = SDSConfig(dtype=str(dtype).removeprefix("torch."), **options)
    guidance = SDSGuidance(unet, vae, scheduler, controlnet, config=sds, device=device)
    if variant.endswith("_vae_nchw"):
        vae.to(memory_format=torch.contiguous_format)
        guidance.channels_last = False  # encode_images: contiguous input
    emb = torch.randn(4, 77, dim, generator=torch.Generator().manual_seed(1))
    guidance.set_text_embeddings(emb, torch.randn(1, 77, dim,
                                                  generator=torch.Generator().manual_seed(2)))
    if variant == "compile_reduce_overhead":
        # torch.compile(mode="reduce-overhead"): UNet and ControlNet replayed as CUDA graphs
        guidance._unet_forward = torch.compile(unet, mode="reduce-overhead")
        guidance._controlnet_forward = torch.compile(controlnet, mode="reduce-overhead")
        guidance = _GraphStepGuidance(guidance)
    cfg = GenerateConfig(prompt="a goblin", resolution=args.resolution,
                         views_per_step=args.views, texture_size=args.texture_size,
                         device=str(device), steps=20000)
    pipe = AvatarPipeline(template, guidance, cfg)
    row: dict = {"variant": variant, "views": args.views, "resolution": args.resolution}
    try:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        t0 = time.perf_counter()
        time_steps(pipe, 0, 1, args.warmup, device, False)  # geometry warm-up (compiles)
        time_steps(pipe, 10001, 2, args.warmup, device, False)  # texture warm-up
        row["warmup_s"] = round(time.perf_counter() - t0, 1)
        geo = time_steps(pipe, 100, 1, args.steps, device, False)
        tex = time_steps(pipe, 10001, 2, args.steps, device, False)
        geo_p = time_steps(pipe, 200, 1, args.steps, device, True)
        tex_p = time_steps(pipe, 12001, 2, args.steps, device, True)
        row.update(geo_ms=round(geo["ms"], 2), tex_ms=round(tex["ms"], 2),
                   geo_guidance_ms=round(geo_p["guidance_ms"], 2),
                   geo_engine_ms=round(geo_p["engine_ms"], 2),
                   tex_guidance_ms=round(tex_p["guidance_ms"], 2),
                   tex_engine_ms=round(tex_p["engine_ms"], 2))
        n = cfg.steps
        geo_steps = n * cfg.texture_from + n * (1 - cfg.texture_from) / 2
        tex_steps = n - geo_steps
        row["20k_min"] = round((geo_steps * geo["ms"] + tex_steps * tex["ms"]) / 6e4, 1)
        # as run() issues them: geometry only, then the alternating second half
        geo_pipe = time_pipelined(pipe, 300, args.steps, device)
        mixed_pipe = time_pipelined(pipe, 14000, 2 * args.steps, device)
        first = n * cfg.texture_from
        row.update(geo_pipelined_ms=round(geo_pipe, 2), mixed_pipelined_ms=round(mixed_pipe, 2),
                   pipelined_20k_min=round((first * geo_pipe + (n - first) * mixed_pipe)
                                           / 6e4, 1))
        # GPU busy time of a pipelined geometry step: beside geo_pipelined_ms it tells whether
        # the loop waits on the GPU (busy close to the step) or on the host
        pipe.step_index = 400
        busy = device_busy_ms(pipe.step_async, args.steps)
        pipe.flush()
        row["geo_busy_ms"] = None if busy is None else round(busy, 2)
        if device.type == "cuda":
            row["peak_gib"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 2)
    except Exception as exc:  # noqa: BLE001 - report the failure in the table, keep going
        row["error"] = f"{type(exc).__name__}: {str(exc)[:300]}"
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--size", choices=("full", "tiny"), default="full")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS),
                    default=["eager", "graphs", "default"])
    ap.add_argument("--resolution", type=int, default=512, help="render size (512)")
    ap.add_argument("--views", type=int, default=1, help="views per iteration (1)")
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20, help="timed iterations per column")
    ap.add_argument("--json", default="generate.json")
    args = ap.parse_args()

    device = torch.device(args.device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda:0")
    dtype = torch.float16 if device.type == "cuda" else torch.float32
    diffusers, _ = _import_diffusion_libraries()
    diffusers.utils.logging.set_verbosity_error()
    template = get_template("makehuman")
    t0 = time.perf_counter()
    parts = build_models(args.size, device, dtype)
    env = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__, "diffusers": diffusers.__version__, "dtype": str(dtype),
        "size": args.size, "template": f"{template.name} ({template.num_vertices} vertices, "
        f"{template.num_faces} faces)", "texture_size": args.texture_size,
        "build_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(env))
    rows = []
    for variant in args.variants:
        row = measure(variant, parts, template, args, device, dtype)
        rows.append(row)
        print(json.dumps(row), flush=True)
    header = ["variant", "geo_ms", "tex_ms", "geo_guidance_ms", "geo_engine_ms",
              "tex_guidance_ms", "tex_engine_ms", "20k_min", "geo_pipelined_ms",
              "mixed_pipelined_ms", "pipelined_20k_min", "geo_busy_ms", "peak_gib", "warmup_s"]
    print()
    print(" ".join(f"{h:>15}" for h in header))
    for row in rows:
        if "error" in row:
            print(f"{row['variant']:>15}  error: {row['error'][:100]}")
            continue
        print(" ".join(f"{row.get(h, '-')!s:>15}" for h in header))
    Path(args.json).write_text(json.dumps({"env": env, "rows": rows}, indent=2))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
