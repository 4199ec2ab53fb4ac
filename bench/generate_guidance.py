"""Cost of one score-distillation step: SD 1.5-architecture UNet, ControlNet and VAE at random
init (the same arithmetic as Realistic Vision 5.1 + ControlNetMediaPipeFace; nothing is
downloaded), run through ``hew.guidance.SDSGuidance`` for 1 and 4 views.

    python bench/generate_guidance.py [--device cuda] [--views 1 4] [--variants ...] [--json F]
    python bench/generate_guidance.py --size tiny --device cpu   # a quick check that it runs

(Full size on a CPU takes minutes a step: it is meant for a GPU.)

One step = draw the MediaPipe-face condition from projected landmarks, resize the renders to
512, VAE encode with gradient, ControlNet + UNet with classifier-free guidance (batch 2B),
the SDS surrogate loss and its backward to the images. Variants:

  eager          fp16 (CUDA), diffusers' default attention (torch SDPA)
  classic_attn   eager with diffusers' non-SDPA attention (what SDPA saves)
  channels_last  eager, UNet / ControlNet / VAE in channels_last
  compile        torch.compile of UNet and ControlNet
  compile_cl     compile + channels_last
  compile_graphs torch.compile(mode="reduce-overhead"): CUDA graphs for UNet and ControlNet
                 (the CFG forward is launch-bound at these sizes)

Times are medians over ``--repeats`` steps in milliseconds after ``--warmup`` steps (compile
happens in the warm-up and is reported separately); "vae" and "unet" split the eager step into
the VAE encode forward+backward and the ControlNet+UNet CFG forward; "cond" is the condition
drawing. "20k min" is 20,000 guidance steps in minutes at that rate.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew.bench.timing import device_sync, median_ms  # noqa: E402
from hew.guidance import SDSConfig, SDSGuidance, draw_mediapipe_face  # noqa: E402
from hew.guidance.weights import _import_diffusion_libraries  # noqa: E402

VARIANTS = ("eager", "classic_attn", "channels_last", "compile", "compile_cl", "compile_graphs")


def build_models(size: str, device: torch.device, dtype: torch.dtype):
    """UNet, ControlNet, VAE and scheduler of SD 1.5's architecture ("full") or a tiny one."""
    diffusers, _ = _import_diffusion_libraries()
    torch.manual_seed(0)
    if size == "full":
        unet_kw = dict(
            sample_size=64, cross_attention_dim=768, attention_head_dim=8,
            block_out_channels=(320, 640, 1280, 1280), layers_per_block=2,
            down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
            up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
        )  # fmt: skip
        vae_kw = dict(block_out_channels=(128, 256, 512, 512), layers_per_block=2, sample_size=512)
        vae_blocks = 4
        cond_channels = (16, 32, 96, 256)
    else:
        unet_kw = dict(
            sample_size=16, cross_attention_dim=32, attention_head_dim=4,
            block_out_channels=(32, 64), layers_per_block=1,
            down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
            up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        )  # fmt: skip
        vae_kw = dict(block_out_channels=(32, 64), layers_per_block=1, sample_size=32)
        vae_blocks = 2
        cond_channels = (16, 32)
    with torch.device(device):  # initialise on the device: seconds instead of a minute on CPU
        unet = diffusers.UNet2DConditionModel(in_channels=4, out_channels=4, **unet_kw)
        controlnet = diffusers.ControlNetModel.from_unet(
            unet, conditioning_embedding_out_channels=cond_channels
        )
        # a trained ControlNet's zero convolutions are not zero: give them weights
        with torch.no_grad():
            for p in controlnet.parameters():
                if not p.any():
                    p.normal_(0.0, 0.02)
        vae = diffusers.AutoencoderKL(
            in_channels=3, out_channels=3, latent_channels=4, scaling_factor=0.18215,
            down_block_types=("DownEncoderBlock2D",) * vae_blocks,
            up_block_types=("UpDecoderBlock2D",) * vae_blocks, **vae_kw,
        )  # fmt: skip
    scheduler = diffusers.DDPMScheduler(
        num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear"
    )
    dim = unet_kw["cross_attention_dim"]
    models = [m.to(dtype=dtype).eval() for m in (unet, controlnet, vae)]
    return (*models, scheduler, dim)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, warmup: int, repeats: int) -> tuple[float, float]:
    """(median ms over repeats, hew.bench.timing.median_ms; seconds spent in warm-up)."""
    t0 = time.perf_counter()
    for _ in range(warmup):
        fn()
    sync(device)
    warm_s = time.perf_counter() - t0
    return median_ms(fn, device_sync(device), repeats), warm_s


def random_landmarks(batch: int, res: int, device) -> torch.Tensor:
    g = torch.Generator().manual_seed(batch)
    return (0.25 + 0.5 * torch.rand(batch, 478, 2, generator=g)).mul(res).to(device)


def measure(guidance: SDSGuidance, variant: str, views: int, args, device) -> dict:
    """One row of the table: the step (and, for eager, its parts) at ``views`` views."""
    row: dict = {"variant": variant, "views": views}
    res = guidance.resolution
    images = torch.rand(views, args.render, args.render, 3, device=device, requires_grad=True)
    landmarks = random_landmarks(views, res, device)
    azimuth = torch.linspace(-40, 40, views)
    elevation = torch.zeros(views)

    def step():
        if variant == "compile_graphs":
            torch.compiler.cudagraph_mark_step_begin()  # last step's graph outputs are dead
        condition = draw_mediapipe_face(landmarks, None, res, res)
        loss, _ = guidance(images, condition, azimuth, elevation, 1, 2)
        loss.backward()
        images.grad = None

    try:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        ms, warm_s = timed(step, device, args.warmup, args.repeats)
        row.update(step_ms=round(ms, 2), warmup_s=round(warm_s, 1))
        row["min_per_20k"] = round(ms * 20000 / 6e4, 1)
        if device.type == "cuda":
            row["peak_gib"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 2)
        if variant != "eager":
            return row
        z = guidance.encode_images(images).detach()
        t = torch.full((views,), 500, device=device)
        text = guidance.text_embeddings(azimuth.to(device), elevation.to(device))
        cond_in = guidance.prepare_condition(draw_mediapipe_face(landmarks, None, res, res))

        def vae_only():
            guidance.encode_images(images).square().sum().backward()
            images.grad = None

        def unet_only():
            guidance.predict_noise(z, t, text, cond_in)

        def cond_only():
            draw_mediapipe_face(landmarks, None, res, res)

        for name, fn in (("vae_ms", vae_only), ("unet_ms", unet_only), ("cond_ms", cond_only)):
            row[name] = round(timed(fn, device, 2, args.repeats)[0], 2)
    except Exception as exc:  # noqa: BLE001 - report the failure in the table, keep going
        row["error"] = f"{type(exc).__name__}: {str(exc)[:300]}"
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--size", choices=("full", "tiny"), default="full")
    ap.add_argument("--views", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--render", type=int, default=512, help="render resolution fed in")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", default="generate_guidance.json")
    args = ap.parse_args()

    device = torch.device(args.device)
    dtype = torch.float16 if device.type == "cuda" else torch.float32
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True
    diffusers, _ = _import_diffusion_libraries()
    diffusers.utils.logging.set_verbosity_error()  # no fp16-cast notices for random-init models
    from diffusers.models.attention_processor import AttnProcessor, AttnProcessor2_0

    t0 = time.perf_counter()
    unet, controlnet, vae, scheduler, dim = build_models(args.size, device, dtype)
    build_s = time.perf_counter() - t0
    params = {
        name: sum(p.numel() for p in m.parameters()) / 1e6
        for name, m in (("unet", unet), ("controlnet", controlnet), ("vae", vae))
    }
    env = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "diffusers": diffusers.__version__,
        "dtype": str(dtype),
        "size": args.size,
        "params_millions": params,
        "build_s": round(build_s, 2),
    }
    print(json.dumps(env))
    emb = torch.randn(4, 77, dim, generator=torch.Generator().manual_seed(1))
    neg = torch.randn(1, 77, dim, generator=torch.Generator().manual_seed(2))

    rows = []
    for variant in args.variants:
        channels_last = variant in ("channels_last", "compile_cl")
        memory_format = torch.channels_last if channels_last else torch.contiguous_format
        for m in (unet, controlnet, vae):
            m.to(memory_format=memory_format)
        processor = AttnProcessor() if variant == "classic_attn" else AttnProcessor2_0()
        unet.set_attn_processor(processor)
        controlnet.set_attn_processor(processor)
        vae.set_attn_processor(processor)
        torch._dynamo.reset()
        try:
            config = SDSConfig(
                dtype=str(dtype).removeprefix("torch."),
                channels_last=channels_last,
                compile=variant.startswith("compile"),
            )
            guidance = SDSGuidance(unet, vae, scheduler, controlnet, config=config, device=device)
            if variant == "compile_graphs":
                guidance._unet_forward = torch.compile(unet, mode="reduce-overhead")
                guidance._controlnet_forward = torch.compile(controlnet, mode="reduce-overhead")
            guidance.set_text_embeddings(emb, neg)
        except Exception as exc:  # noqa: BLE001 - report the variant as failed, keep going
            print(f"{variant}: setup failed: {type(exc).__name__}: {exc}")
            rows.append({"variant": variant, "error": f"{type(exc).__name__}: {exc}"})
            continue
        for views in args.views:
            row = measure(guidance, variant, views, args, device)
            rows.append(row)
            print(json.dumps(row), flush=True)
        guidance = None

    header = ["variant", "views", "step_ms", "vae_ms", "unet_ms", "cond_ms", "min_per_20k",
              "peak_gib", "warmup_s"]  # fmt: skip
    print()
    print(" ".join(f"{h:>14}" for h in header))
    for row in rows:
        if "error" in row and "step_ms" not in row:
            print(f"{row['variant']:>14} {row.get('views', ''):>14}  error: {row['error'][:80]}")
            continue
        print(" ".join(f"{row.get(h, '-')!s:>14}" for h in header))
    Path(args.json).write_text(json.dumps({"env": env, "rows": rows}, indent=2))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
