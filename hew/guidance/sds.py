"""Score distillation (SDS) with a Stable Diffusion 1.5-family model and ControlNetMediaPipeFace.

The renderer's images are resized to the model's resolution, encoded by the VAE (with gradient),
noised to a random timestep ``t``, denoised by the ControlNet-conditioned UNet with
classifier-free guidance, and the residual ``w(t) (eps_hat - eps)`` is handed back as the gradient
of the latents through the surrogate loss ``0.5 ||z - sg(z - grad)||^2 / B`` (DreamFusion;
threestudio's and TADA's formulation). Weights come through diffusers from a hub id or a local
directory; when they cannot be reached, loading fails at once with ``GuidanceUnavailable``, whose
message names the models and how to point hew at a local copy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from hew.device import torch_device
from hew.errors import HewError
from hew.guidance.acceleration import (
    CapturedCall,
    CompiledOrEager,
    _fuse_qkv,
    _graph_key,
    _on_by_default,
    use_group_norm_nhwc,
)
from hew.guidance.weights import GuidanceModels, load_components
from hew.run.settings import check_settings, setting

DEFAULT_NEGATIVE_PROMPT = "unrealistic, blurry, low quality, saturated, low contrast"

# View-dependent prompt suffixes, indexed by ``view_direction``.
VIEW_SUFFIXES = ("front view", "side view", "back view", "overhead view")
FRONT, SIDE, BACK, OVERHEAD = range(4)

ANNEAL_SCHEDULES = ("none", "linear", "sqrt")
WEIGHTINGS = ("sds", "sqrt_alpha", "uniform")


class GuidanceInputError(HewError, ValueError):
    """Images, conditions, cameras or settings given to the guidance are malformed."""


# --------------------------------------------------------------------------------------------
# Schedules and weights


@dataclass
class SDSConfig:
    """Settings of the score distillation.

    guidance_scale: classifier-free guidance scale (100 for SDS, DreamFusion and TADA).
    conditioning_scale: the ControlNet residual scale.
    min_step_percent, max_step_percent: t ~ U[min, max] * num_train_timesteps.
    anneal: "none" keeps that range; "linear" / "sqrt" lower its upper bound from
        max_step_percent to anneal_end_max_percent as step / total_steps (or its square root)
        goes from 0 to 1 (coarse structure first, detail later).
    weighting: w(t) = 1 - alpha_bar ("sds", DreamFusion), sqrt(alpha_bar) (1 - alpha_bar)
        ("sqrt_alpha", TADA and Fantasia3D), or 1 ("uniform").
    grad_clip: clamp each entry of the latent gradient to [-grad_clip, grad_clip] (None: off);
        non-finite entries are always replaced by 0 first.
    view_prompts: append "front view" / "side view" / "back view" / "overhead view".
    resolution: render size fed to the VAE (None: the UNet's sample_size times the VAE's scale).
    sample_posterior: sample the VAE posterior (True, as threestudio) or take its mean.
    dtype: "float16" / "float32" (None: float16 on CUDA, float32 on CPU).
    compile: torch.compile UNet and ControlNet; compile_vae: torch.compile the VAE encoder's
        forward and backward (the SDS step's largest activations: fused group norms and SiLUs
        at the full render resolution); channels_last: channels-last weights and VAE input.
        None (the defaults): on for CUDA when Triton is installed, off on the CPU. Together
        with the CUDA graphs they halve the guidance's GPU time (docs/benchmarks.md); the first
        step compiles, a minute or two, less once Inductor's on-disk cache holds the kernels.
        A compilation that fails warns and runs that network uncompiled.
    vae_math_attention: run the VAE's attention (one head of width 512 over every latent
        pixel) as plain matmuls + softmax instead of scaled_dot_product_attention: flash
        attention does not take that head width, and the memory-efficient kernel SDPA falls
        back to is slow in its backward (docs/benchmarks.md), while the matmuls' score matrix
        is only [4096, 4096] per view.
    vae_group_norm_nhwc: compute the VAE encoder's group norms on the NHWC view of their
        channels_last input (group_norm_nhwc). Inductor otherwise lowers them through an
        NCHW reshape, and cuDNN's channels_last convolution backward then copies every
        gradient it receives back to channels_last; avoiding those copies shortens the step
        (docs/benchmarks.md, default against default_no_gn). None (the default): on where
        channels_last and compile_vae both are (where it was measured).
    cuda_graphs: on CUDA, replay the ControlNet + UNet noise prediction and the VAE encoder
        (forward and backward) as CUDA graphs, one per input shape, captured on first use: an
        eager step issues a few thousand small kernels from Python and the GPU waits on them
        (docs/benchmarks.md). With ``compile`` / ``compile_vae`` the compiled functions are
        captured once compiled (the warm-up before each capture compiles them), so the fused
        kernels replay without Python in between. None (the default): on for CUDA. Ignored
        on the CPU.
    cudnn_benchmark: on CUDA, let cuDNN time its convolution algorithms for each shape on
        first use (torch.backends.cudnn.benchmark, a process-wide switch set when the
        guidance is built): the shapes never change during a run.
    seed: seed of the guidance's own random generator (timesteps, noise, posterior samples).
    """

    guidance_scale: float = setting(100.0, check=("nonnegative",))
    conditioning_scale: float = setting(1.0, check=("nonnegative",))
    min_step_percent: float = setting(0.02, check=("unit_interval",))
    max_step_percent: float = setting(0.98, check=("unit_interval",))
    anneal: str = setting("none", choices=ANNEAL_SCHEDULES)
    anneal_end_max_percent: float = setting(0.5, check=("unit_interval",))
    weighting: str = setting("sds", choices=WEIGHTINGS)
    grad_clip: float | None = setting(None, check=("positive",))
    view_prompts: bool = True
    resolution: int | None = None
    sample_posterior: bool = True
    dtype: str | None = setting(None, choices=("float16", "float32", "bfloat16"))
    channels_last: bool | None = None
    compile: bool | None = None
    compile_vae: bool | None = None
    vae_math_attention: bool = True
    vae_group_norm_nhwc: bool | None = None
    cuda_graphs: bool | None = None
    cudnn_benchmark: bool = True
    seed: int = 0

    def validate(self) -> None:
        """Convert every field to its declared type and check it (``hew.run.settings
        .check_settings``: the checks in the fields' metadata, then ``check_rules``), raising
        GuidanceInputError naming the first bad setting."""
        check_settings(self, GuidanceInputError)

    def check_rules(self) -> None:
        """The rules between fields (each field's own checks are in its metadata)."""
        if not 0.0 <= self.min_step_percent <= self.max_step_percent <= 1.0:
            raise GuidanceInputError(
                "need 0 <= min_step_percent <= max_step_percent <= 1, got "
                f"{self.min_step_percent} and {self.max_step_percent}"
            )
        if self.anneal != "none" and not (
            self.min_step_percent <= self.anneal_end_max_percent <= self.max_step_percent
        ):
            raise GuidanceInputError(
                "anneal_end_max_percent must lie in [min_step_percent, max_step_percent], got "
                f"{self.anneal_end_max_percent}"
            )
        if self.resolution is not None and self.resolution < 8:
            raise GuidanceInputError(f"resolution must be at least 8, got {self.resolution}")


def timestep_bounds(config: SDSConfig, step: int, total_steps: int) -> tuple[float, float]:
    """The annealed range ``(low, high)`` of t as fractions of the training timesteps at
    ``step`` of ``total_steps`` (see SDSConfig.anneal)."""
    if total_steps < 1 or not 0 <= step <= total_steps:
        raise GuidanceInputError(
            f"need 0 <= step <= total_steps, total_steps >= 1: {step}, {total_steps}"
        )
    low, high = config.min_step_percent, config.max_step_percent
    progress = step / total_steps
    if config.anneal == "linear":
        high = high - (high - config.anneal_end_max_percent) * progress
    elif config.anneal == "sqrt":
        high = high - (high - config.anneal_end_max_percent) * math.sqrt(progress)
    return low, high


def sds_weight(alphas_cumprod_t: torch.Tensor, weighting: str) -> torch.Tensor:
    """w(t) from alpha_bar_t [B]: see SDSConfig.weighting."""
    if weighting == "sds":
        return 1.0 - alphas_cumprod_t
    if weighting == "sqrt_alpha":
        return alphas_cumprod_t.sqrt() * (1.0 - alphas_cumprod_t)
    if weighting == "uniform":
        return torch.ones_like(alphas_cumprod_t)
    raise GuidanceInputError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")


def view_direction(azimuth: torch.Tensor, elevation: torch.Tensor) -> torch.Tensor:
    """Index into VIEW_SUFFIXES for each camera.

    azimuth [B] degrees, 0 looking at the face from the front, +-180 from behind; elevation [B]
    degrees, positive above the head. Overhead above 60 degrees elevation; else front for
    |azimuth| < 45, back for |azimuth| > 135, side between. Returns [B] int64.
    """
    az = torch.remainder(azimuth.float() + 180.0, 360.0) - 180.0  # (-180, 180]
    view = torch.full_like(az, SIDE, dtype=torch.int64)
    view = torch.where(az.abs() < 45.0, torch.full_like(view, FRONT), view)
    view = torch.where(az.abs() > 135.0, torch.full_like(view, BACK), view)
    return torch.where(elevation.float() > 60.0, torch.full_like(view, OVERHEAD), view)


def view_prompt(prompt: str, view: int) -> str:
    """``prompt`` with the suffix of view index ``view``: "a goblin, front view"."""
    return f"{prompt}, {VIEW_SUFFIXES[view]}"


class KeptComponents:
    """Loaded components kept for every later guidance of this process (a ``hew batch``
    worker runs many jobs): keyed by the resolved model sources, the dtype, the device and the
    settings with which SDSGuidance changes the modules in place (channels-last, compiled,
    the VAE's attention and group norm), so a guidance built from kept components is the one a
    fresh load builds. Thread-safe (several jobs share a
    GPU's worker); the guidance itself is not shared: each job builds its own (its seed, its
    prompt), over the same frozen modules."""

    def __init__(self) -> None:
        import threading

        self._parts: dict[tuple, dict[str, Any]] = {}
        self._lock = threading.Lock()

    def components(self, models: GuidanceModels | None, dtype: torch.dtype,
                   device: torch.device, config: SDSConfig) -> dict[str, Any]:
        models = models or GuidanceModels()
        channels_last = _on_by_default(config.channels_last, device)
        compile_vae = _on_by_default(config.compile_vae, device)
        key = (repr(dataclasses.asdict(models.resolved())), str(dtype), str(device),
               channels_last, _on_by_default(config.compile, device), compile_vae,
               config.vae_math_attention,
               config.vae_group_norm_nhwc if config.vae_group_norm_nhwc is not None
               else channels_last and compile_vae)
        with self._lock:
            if key not in self._parts:
                self._parts[key] = load_components(models, dtype)
            return dict(self._parts[key])


_KEPT: list[KeptComponents] = []


@contextlib.contextmanager
def keep_components(kept: KeptComponents):
    """Within this block, ``SDSGuidance.from_pretrained`` (so ``hew.generate.load_guidance``)
    takes its components from ``kept``, loading each set from disk once."""
    _KEPT.append(kept)
    try:
        yield kept
    finally:
        _KEPT.remove(kept)


class SDSGuidance:
    """Score distillation from a ControlNet-conditioned Stable Diffusion model.

    Build it with ``SDSGuidance.from_pretrained(GuidanceModels(...), SDSConfig(...))`` (or from
    components already in memory), give it a prompt with ``set_prompt``, then call it on each
    batch of renders::

        loss, info = guidance(images, condition, azimuth, elevation, step, total_steps)
        (lambda_sds * loss).backward()  # d loss / d images is the SDS gradient

    Text embeddings are computed once per prompt (all four view suffixes and the negative
    prompt); the networks are frozen and run without autograd except the VAE encoder.
    """

    def __init__(
        self,
        unet,
        vae,
        scheduler,
        controlnet=None,
        text_encoder=None,
        tokenizer=None,
        config: SDSConfig | None = None,
        device: str | torch.device | None = None,
    ) -> None:
        self.config = config or SDSConfig()
        self.config.validate()
        self.device = torch.device(device) if device is not None else torch_device()
        if self.config.dtype is not None:
            self.dtype = getattr(torch, self.config.dtype)
        else:
            self.dtype = torch.float16 if self.device.type == "cuda" else torch.float32
        self.unet, self.vae, self.controlnet = unet, vae, controlnet
        self.text_encoder, self.tokenizer = text_encoder, tokenizer
        for module in (unet, vae, controlnet, text_encoder):
            if module is not None:
                module.requires_grad_(False)
                module.eval()
                if module.dtype != self.dtype:
                    module.to(dtype=self.dtype)
                module.to(self.device)
        if self.config.vae_math_attention and hasattr(vae, "set_attn_processor"):
            from diffusers.models.attention_processor import AttnProcessor

            vae.set_attn_processor(AttnProcessor())
        self.channels_last = _on_by_default(self.config.channels_last, self.device)
        self.use_compile = _on_by_default(self.config.compile, self.device)
        self.use_compile_vae = _on_by_default(self.config.compile_vae, self.device)
        self.vae_group_norm_nhwc = self.config.vae_group_norm_nhwc
        if self.vae_group_norm_nhwc is None:  # measured only with both on
            self.vae_group_norm_nhwc = self.channels_last and self.use_compile_vae
        if self.vae_group_norm_nhwc:
            use_group_norm_nhwc(vae.encoder)
        if self.channels_last:
            for module in (unet, vae, controlnet):
                if module is not None:
                    module.to(memory_format=torch.channels_last)
        self.scheduler = scheduler
        self.num_train_timesteps = int(scheduler.config.num_train_timesteps)
        self.prediction_type = getattr(scheduler.config, "prediction_type", "epsilon")
        if self.prediction_type not in ("epsilon", "v_prediction", "sample"):
            raise GuidanceInputError(f"unsupported prediction_type {self.prediction_type!r}")
        self.alphas_cumprod = scheduler.alphas_cumprod.to(self.device, torch.float32)
        self.vae_scale = 2 ** (len(vae.config.block_out_channels) - 1)
        self.resolution = int(self.config.resolution or unet.config.sample_size * self.vae_scale)
        if self.resolution % self.vae_scale:
            raise GuidanceInputError(
                f"resolution {self.resolution} must be a multiple of the VAE's scale "
                f"{self.vae_scale}"
            )
        self.scaling_factor = float(vae.config.scaling_factor)
        self.shift_factor = float(getattr(vae.config, "shift_factor", None) or 0.0)
        self.generator = torch.Generator(device=self.device).manual_seed(int(self.config.seed))
        if self.device.type == "cuda" and self.config.cudnn_benchmark:
            torch.backends.cudnn.benchmark = True
        self._unet_forward, self._controlnet_forward = unet, controlnet
        if self.use_compile:
            for module in (unet, controlnet):
                _fuse_qkv(module)
            self._unet_forward = CompiledOrEager(unet, "UNet")
            if controlnet is not None:
                self._controlnet_forward = CompiledOrEager(controlnet, "ControlNet")
        self._encoder_forward = self._encoder_moments
        if self.use_compile_vae:
            self._encoder_forward = CompiledOrEager(self._encoder_moments, "VAE encoder")
        self._graphs: dict[tuple, Any] = {}  # cuda_graphs: captured calls per input shape
        self.prompt: str | None = None
        self.negative_prompt: str | None = None
        self._view_embeddings: torch.Tensor | None = None  # [V, L, D], V = 4 or 1
        self._negative_embeddings: torch.Tensor | None = None  # [1, L, D]
        self._embedding_cache: dict[str, torch.Tensor] = {}

    @classmethod
    def from_pretrained(
        cls,
        models: GuidanceModels | None = None,
        config: SDSConfig | None = None,
        device: str | torch.device | None = None,
    ) -> SDSGuidance:
        """Load every component (see GuidanceModels) and build the guidance. Raises
        GuidanceUnavailable before anything is moved to the device when weights are missing."""
        config = config or SDSConfig()
        config.validate()
        device = torch.device(device) if device is not None else torch_device()
        if config.dtype is not None:
            dtype = getattr(torch, config.dtype)
        else:
            dtype = torch.float16 if device.type == "cuda" else torch.float32
        kept = _KEPT[-1] if _KEPT else None
        if kept is None:
            parts = load_components(models, dtype)
        else:
            parts = kept.components(models, dtype, device, config)
        return cls(config=config, device=device, **parts)

    # ---- prompts

    @torch.no_grad()
    def encode_text(self, texts: list[str]) -> torch.Tensor:
        """CLIP text embeddings [len(texts), L, D] (last hidden state, as SD 1.5 uses)."""
        if self.text_encoder is None or self.tokenizer is None:
            raise GuidanceInputError(
                "this guidance has no text encoder: give embeddings with set_text_embeddings"
            )
        missing = [t for t in texts if t not in self._embedding_cache]
        if missing:
            tokens = self.tokenizer(
                missing,
                padding="max_length",
                max_length=self.tokenizer.model_max_length,
                truncation=True,
                return_tensors="pt",
            )
            hidden = self.text_encoder(tokens.input_ids.to(self.device))[0]
            for text, emb in zip(missing, hidden, strict=True):
                self._embedding_cache[text] = emb.to(self.dtype)
        return torch.stack([self._embedding_cache[t] for t in texts])

    def set_prompt(self, prompt: str, negative_prompt: str = DEFAULT_NEGATIVE_PROMPT) -> None:
        """Encode ``prompt`` (with each view suffix when config.view_prompts) and the negative
        prompt once; later calls reuse the embeddings."""
        if not isinstance(prompt, str) or not prompt.strip():
            raise GuidanceInputError("the prompt must be a non-empty string")
        if self.config.view_prompts:
            texts = [view_prompt(prompt, v) for v in range(len(VIEW_SUFFIXES))]
        else:
            texts = [prompt]
        self._view_embeddings = self.encode_text(texts)
        self._negative_embeddings = self.encode_text([negative_prompt or ""])
        self.prompt, self.negative_prompt = prompt, negative_prompt

    def set_text_embeddings(self, view_embeddings: torch.Tensor, negative: torch.Tensor) -> None:
        """Give text embeddings directly: view_embeddings [4, L, D] (one per VIEW_SUFFIXES entry)
        or [1, L, D] (one for every view); negative [1, L, D] (or [L, D])."""
        if negative.ndim == 2:
            negative = negative[None]
        if view_embeddings.ndim != 3 or view_embeddings.shape[0] not in (1, len(VIEW_SUFFIXES)):
            raise GuidanceInputError(
                "view_embeddings must be [4, L, D] or [1, L, D], got "
                f"{tuple(view_embeddings.shape)}"
            )
        if negative.shape != (1, *view_embeddings.shape[1:]):
            raise GuidanceInputError(
                f"negative must be [1, L, D] = [1, {view_embeddings.shape[1]}, "
                f"{view_embeddings.shape[2]}], got {tuple(negative.shape)}"
            )
        self._view_embeddings = view_embeddings.to(self.device, self.dtype)
        self._negative_embeddings = negative.to(self.device, self.dtype)
        self.prompt, self.negative_prompt = None, None

    def text_embeddings(self, azimuth: torch.Tensor, elevation: torch.Tensor) -> torch.Tensor:
        """Conditional embeddings per camera [B, L, D], picked by view direction."""
        if self._view_embeddings is None:
            raise GuidanceInputError("no prompt: call set_prompt (or set_text_embeddings) first")
        if self._view_embeddings.shape[0] == 1:
            return self._view_embeddings.expand(azimuth.shape[0], -1, -1)
        return self._view_embeddings[view_direction(azimuth, elevation)]

    # ---- the pieces of one step

    def sample_timesteps(self, batch: int, step: int, total_steps: int) -> torch.Tensor:
        """Integer timesteps [B] drawn uniformly from the annealed range."""
        low, high = timestep_bounds(self.config, step, total_steps)
        t_low = int(round(low * (self.num_train_timesteps - 1)))
        t_high = max(t_low, int(round(high * (self.num_train_timesteps - 1))))
        return torch.randint(
            t_low, t_high + 1, (batch,), generator=self.generator, device=self.device
        )

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Latents [B, 4, R/s, R/s] float32 of images [B, H, W, 3] in [0, 1], with gradient."""
        x = images.permute(0, 3, 1, 2)
        if x.shape[-2:] != (self.resolution, self.resolution):
            x = F.interpolate(
                x, (self.resolution, self.resolution), mode="bilinear", align_corners=False
            )
        x = (x * 2.0 - 1.0).to(self.device, self.dtype)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)  # as the encoder's weights
        mean, std = self._vae_moments(x)
        z = mean
        if self.config.sample_posterior:
            # as DiagonalGaussianDistribution.sample, with the guidance's generator
            z = mean + std * torch.randn(mean.shape, generator=self.generator,
                                         device=mean.device, dtype=mean.dtype)
        return (z.float() - self.shift_factor) * self.scaling_factor

    def _encoder_moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the VAE posterior, as ``vae.encode(x).latent_dist`` (diffusers'
        DiagonalGaussianDistribution) without the wrapper objects, so torch.compile sees one
        graph."""
        vae = self.vae
        if getattr(vae, "use_tiling", False) or getattr(vae, "use_slicing", False):
            posterior = vae.encode(x).latent_dist
            return posterior.mean, posterior.std
        moments = vae.encoder(x)
        if getattr(vae, "quant_conv", None) is not None:
            moments = vae.quant_conv(moments)
        mean, logvar = torch.chunk(moments, 2, dim=1)
        logvar = torch.clamp(logvar, -30.0, 20.0)
        return mean, torch.exp(0.5 * logvar)

    def _vae_moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The VAE posterior's mean and std [B, 4, h, w] of x [B, 3, R, R] in [-1, 1]; with
        ``cuda_graphs`` through graphs of the encoder's forward and backward."""
        # graphed only where a backward follows (the SDS step); a no-grad encode stays eager
        if not (self._use_graphs() and x.requires_grad and torch.is_grad_enabled()):
            return self._encoder_forward(x)
        fn = self._captured(("vae", *_graph_key((x,))), lambda: torch.cuda.make_graphed_callables(
            self._encoder_forward, (x.detach().clone().requires_grad_(True),)))
        return fn(x)

    def _use_graphs(self) -> bool:
        return self.config.cuda_graphs is not False and self.device.type == "cuda"

    def _captured(self, key: tuple, capture: Callable[[], Any]) -> Any:
        """The graphed callable for ``key`` (a name and the input shapes), captured on first
        use."""
        if key not in self._graphs:
            self._graphs[key] = capture()
        return self._graphs[key]

    def prepare_condition(self, condition: torch.Tensor) -> torch.Tensor:
        """ControlNet input [B, 3, R, R] in [0, 1] from condition images [B, H, W, 3] in [0, 1]
        (nearest resize: lines keep their colours; draw at R to keep their thickness)."""
        c = condition.permute(0, 3, 1, 2).float()
        if c.shape[-2:] != (self.resolution, self.resolution):
            c = F.interpolate(c, (self.resolution, self.resolution), mode="nearest-exact")
        return c.to(self.device, self.dtype)

    @torch.no_grad()
    def predict_noise(
        self,
        latents_noisy: torch.Tensor,
        timesteps: torch.Tensor,
        text: torch.Tensor,
        condition: torch.Tensor | None,
    ) -> torch.Tensor:
        """Classifier-free guided noise estimate eps_hat [B, 4, h, w] float32.

        latents_noisy [B, 4, h, w]; timesteps [B] int; text [B, L, D] conditional embeddings;
        condition [B, 3, R, R] ControlNet input (None: no ControlNet). The unconditional half
        uses the negative prompt; the ControlNet residuals apply to both halves (as diffusers'
        pipeline does without guess mode).
        """
        batch = latents_noisy.shape[0]
        x = torch.cat([latents_noisy, latents_noisy]).to(self.dtype)
        t = torch.cat([timesteps, timesteps])
        emb = torch.cat([text, self._negative_embeddings.expand(batch, -1, -1)])
        cond = None
        if condition is not None and self.controlnet is not None:
            cond = torch.cat([condition, condition])
        args = (x, t, emb, cond)
        if self._use_graphs():
            fn = self._captured(("noise", *_graph_key(args)),
                                lambda: CapturedCall(self._networks, args))
            out = fn(*args).float()  # read before the next replay overwrites it
        else:
            out = self._networks(*args).float()
        if self.prediction_type != "epsilon":
            ab = self.alphas_cumprod[t].view(-1, 1, 1, 1)
            xt = x.float()
            if self.prediction_type == "v_prediction":
                out = ab.sqrt() * out + (1.0 - ab).sqrt() * xt
            else:  # "sample": the network predicts x0
                out = (xt - ab.sqrt() * out) / (1.0 - ab).sqrt()
        cond, uncond = out.chunk(2)
        return uncond + self.config.guidance_scale * (cond - uncond)

    def _networks(self, x: torch.Tensor, t: torch.Tensor, emb: torch.Tensor,
                  cond: torch.Tensor | None) -> torch.Tensor:
        """ControlNet (when ``cond`` is given) and UNet on the doubled batch: raw output."""
        extra: dict[str, Any] = {}
        if cond is not None:
            down, mid = self._controlnet_forward(
                x,
                t,
                encoder_hidden_states=emb,
                controlnet_cond=cond,
                conditioning_scale=float(self.config.conditioning_scale),
                return_dict=False,
            )
            extra = {"down_block_additional_residuals": down, "mid_block_additional_residual": mid}
        return self._unet_forward(x, t, encoder_hidden_states=emb, return_dict=False, **extra)[0]

    # ---- one SDS step

    def _check(self, images, condition, azimuth, elevation):
        if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[-1] != 3:
            shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images)
            raise GuidanceInputError(f"images must be a [B, H, W, 3] tensor, got {shape}")
        if not torch.is_floating_point(images):
            raise GuidanceInputError(f"images must be floating point in [0, 1], got {images.dtype}")
        batch = images.shape[0]
        if condition is not None:
            if (
                not isinstance(condition, torch.Tensor)
                or condition.ndim != 4
                or condition.shape[0] != batch
                or condition.shape[-1] != 3
            ):
                shape = tuple(condition.shape) if isinstance(condition, torch.Tensor) else condition
                raise GuidanceInputError(f"condition must be [B={batch}, H, W, 3], got {shape}")
        cams = []
        for name, value in (("azimuth", azimuth), ("elevation", elevation)):
            value = torch.as_tensor(value, dtype=torch.float32, device=self.device)
            if value.ndim == 0:
                value = value.expand(batch)
            if value.shape != (batch,):
                raise GuidanceInputError(
                    f"{name} must be [B={batch}] degrees, got {tuple(value.shape)}"
                )
            cams.append(value)
        return cams

    def __call__(
        self,
        images: torch.Tensor,
        condition: torch.Tensor | None,
        azimuth: torch.Tensor,
        elevation: torch.Tensor,
        step: int,
        total_steps: int,
        *,
        timesteps: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        """One score-distillation step.

        images [B, H, W, 3] float in [0, 1] (the renders, with autograd to the mesh/texture);
        condition [B, H', W', 3] in [0, 1] (draw_mediapipe_face; None: no ControlNet);
        azimuth, elevation [B] degrees (view_direction's convention); step of total_steps drives
        the timestep annealing. ``timesteps`` [B] and ``noise`` (latent-shaped) override the
        random draws (tests, reproductions).

        Returns ``(loss, info)``: loss a float32 scalar whose gradient w.r.t. the latents is
        ``grad / B`` with ``grad = clip(nan_to_num(w(t) (eps_hat - eps)))`` (so w.r.t. images,
        that pulled back through the VAE encoder); its value is ``0.5 ||grad||^2 / B`` and
        carries no meaning beyond that. info holds detached tensors: timesteps [B], weights [B],
        views [B], grad_norm, grad_mean, grad_abs_max, nonfinite (count replaced by 0).
        """
        azimuth, elevation = self._check(images, condition, azimuth, elevation)
        timestep_bounds(self.config, step, total_steps)  # reject a bad step before any work
        batch = images.shape[0]
        text = self.text_embeddings(azimuth, elevation)
        latents = self.encode_images(images)
        if timesteps is None:
            timesteps = self.sample_timesteps(batch, step, total_steps)
        else:
            timesteps = torch.as_tensor(timesteps)
            if timesteps.shape != (batch,):
                raise GuidanceInputError(
                    f"timesteps must be [B={batch}], got {tuple(timesteps.shape)}"
                )
            timesteps = timesteps.to(self.device, torch.int64)
            if bool(((timesteps < 0) | (timesteps >= self.num_train_timesteps)).any()):
                raise GuidanceInputError(
                    f"timesteps must lie in [0, {self.num_train_timesteps - 1}], got "
                    f"{timesteps.tolist()}"
                )
        if noise is None:
            noise = torch.randn(
                latents.shape, generator=self.generator, device=self.device, dtype=torch.float32
            )
        elif noise.shape != latents.shape:
            raise GuidanceInputError(
                f"noise must be {tuple(latents.shape)}, got {tuple(noise.shape)}"
            )
        noise = noise.to(self.device, torch.float32)
        ab = self.alphas_cumprod[timesteps].view(-1, 1, 1, 1)
        with torch.no_grad():
            noisy = ab.sqrt() * latents.detach() + (1.0 - ab).sqrt() * noise
            cond = self.prepare_condition(condition) if condition is not None else None
            eps_hat = self.predict_noise(noisy, timesteps, text, cond)
            weight = sds_weight(ab.view(-1), self.config.weighting)
            grad = weight.view(-1, 1, 1, 1) * (eps_hat - noise)
            finite = torch.isfinite(grad)
            grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
            if self.config.grad_clip is not None:
                grad = grad.clamp(-self.config.grad_clip, self.config.grad_clip)
        target = (latents - grad).detach()
        loss = 0.5 * F.mse_loss(latents, target, reduction="sum") / batch
        info = {
            "timesteps": timesteps.detach(),
            "weights": weight.detach(),
            "views": view_direction(azimuth, elevation),
            "grad_norm": grad.norm(),
            "grad_mean": grad.mean(),
            "grad_abs_max": grad.abs().max(),
            "nonfinite": (~finite).sum(),
        }
        return loss, info
