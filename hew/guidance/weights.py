"""Loading the guidance's weights: local directories or Hugging Face hub ids (offline unless
``HEW_ALLOW_DOWNLOAD=1``), and the check that the pieces belong together.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import importlib.util
import os
import socket
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlparse

import torch

from hew.errors import HewError

DEFAULT_BASE_MODEL = "SG161222/Realistic_Vision_V5.1_noVAE"
DEFAULT_VAE = "stabilityai/sd-vae-ft-mse"
DEFAULT_CONTROLNET = "CrucibleAI/ControlNetMediaPipeFace"
DEFAULT_CONTROLNET_SUBFOLDER = "diffusion_sd15"

# Environment variables that override the default model sources (a hub id or a local directory).
ENV_BASE_MODEL = "HEW_SD_MODEL"
ENV_VAE = "HEW_SD_VAE"
ENV_CONTROLNET = "HEW_CONTROLNET"
ENV_ALLOW_DOWNLOAD = "HEW_ALLOW_DOWNLOAD"  # "1": fetch missing weights from the hub


class GuidanceUnavailable(HewError, RuntimeError):
    """The diffusion model's weights (or the libraries to run it) cannot be loaded here."""


# --------------------------------------------------------------------------------------------
# Model sources


def _env_or(name: str, default: str | None) -> str | None:
    value = os.environ.get(name)
    if value is None:
        return default
    return None if value.strip().lower() in ("", "none") else value


@dataclass
class GuidanceModels:
    """Where the diffusion components come from: each a hub id or a local directory.

    ``base`` holds ``unet/``, ``text_encoder/``, ``tokenizer/``, ``scheduler/`` (and ``vae/``,
    used when ``vae`` is None); ``vae`` is a separate VAE (its files at ``vae_subfolder``, default
    the root); ``controlnet`` the ControlNet (files at ``controlnet_subfolder``; None: plain SDS
    without ControlNet). A local directory holding the files at its root also works when the
    subfolder does not exist in it. Defaults come from ``HEW_SD_MODEL``, ``HEW_SD_VAE`` and
    ``HEW_CONTROLNET`` when set ("none" disables the separate VAE or the ControlNet), else the
    paper's models. With ``local_files_only`` (the default: hew uses no network at run time)
    only local directories and the Hugging Face cache are read; ``local_files_only=False``, or
    ``HEW_ALLOW_DOWNLOAD=1``, lets missing weights download from the hub (``HF_HUB_OFFLINE=1``
    forbids it again). ``cache_dir`` overrides the Hugging Face cache. ``base_revision``,
    ``vae_revision``, ``controlnet_revision``: the hub revision (commit) of a hub id (None: the
    cache's newest); ``resolved()`` fills them in, as a run's config.yaml records them.
    """

    base: str = field(default_factory=lambda: _env_or(ENV_BASE_MODEL, DEFAULT_BASE_MODEL))
    vae: str | None = field(default_factory=lambda: _env_or(ENV_VAE, DEFAULT_VAE))
    vae_subfolder: str | None = None
    controlnet: str | None = field(
        default_factory=lambda: _env_or(ENV_CONTROLNET, DEFAULT_CONTROLNET)
    )
    controlnet_subfolder: str | None = DEFAULT_CONTROLNET_SUBFOLDER
    cache_dir: str | None = None
    local_files_only: bool = field(
        default_factory=lambda: (
            os.environ.get(ENV_ALLOW_DOWNLOAD, "").strip().lower() not in ("1", "true", "yes", "on")
        )
    )
    base_revision: str | None = None
    vae_revision: str | None = None
    controlnet_revision: str | None = None

    def resolved(self) -> GuidanceModels:
        """These sources made exact, as a run records them: local directories as absolute
        paths, hub ids with the revision the local cache holds (where none is set)."""
        out = dataclasses.replace(self)
        for name, subfolder in (("base", "unet"), ("vae", self.vae_subfolder),
                                ("controlnet", self.controlnet_subfolder)):
            source = getattr(self, name)
            if source is None:
                continue
            path = os.path.expanduser(source)
            if os.path.isdir(path):
                setattr(out, name, os.path.abspath(path))
            elif not _looks_like_path(source) and getattr(self, f"{name}_revision") is None:
                setattr(out, f"{name}_revision", _cached_revision(source, subfolder,
                                                                  self.cache_dir))
        return out

    def describe(self) -> str:
        """One line per component: what hew will load and from where."""
        vae = self.vae if self.vae else f"{self.base} (subfolder vae)"
        if self.vae and self.vae_subfolder:
            vae += f" (subfolder {self.vae_subfolder})"
        if self.controlnet is None:
            controlnet = "none"
        else:
            controlnet = self.controlnet
            if self.controlnet_subfolder:
                controlnet += f" (subfolder {self.controlnet_subfolder})"
        return (
            f"  base model  {self.base}  (unet/, text_encoder/, tokenizer/, scheduler/)\n"
            f"  VAE         {vae}\n"
            f"  ControlNet  {controlnet}"
        )


def _hub_offline(models: GuidanceModels) -> bool:
    flag = os.environ.get("HF_HUB_OFFLINE", "").strip().lower()
    return models.local_files_only or flag in ("1", "true", "yes", "on")


def _hub_reachable(timeout: float = 3.0) -> bool:
    """A quick TCP probe of the hub endpoint, so that an unreachable hub fails in seconds rather
    than after huggingface_hub's retries (minutes over six components)."""
    endpoint = os.environ.get("HF_ENDPOINT", "https://huggingface.co")
    url = urlparse(endpoint)
    host = url.hostname or "huggingface.co"
    port = url.port or (80 if url.scheme == "http" else 443)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _cached_revision(repo_id: str, subfolder: str | None, cache_dir: str | None) -> str | None:
    """The commit of hub model ``repo_id`` that the Hugging Face cache holds (None: none)."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    filename = f"{subfolder}/config.json" if subfolder else "config.json"
    found = try_to_load_from_cache(repo_id, filename, cache_dir=cache_dir)
    if not isinstance(found, str):
        return None
    parts = os.path.normpath(found).split(os.sep)  # .../snapshots/<commit>/<subfolder>/...
    return parts[parts.index("snapshots") + 1] if "snapshots" in parts else None


def _looks_like_path(source: str) -> bool:
    # hub ids are "name" or "owner/name"; anything else names a directory
    return source.startswith(("/", ".", "~")) or "\\" in source or source.count("/") > 1


def _unavailable_message(
    what: str, source: str, subfolder: str | None, tried: list[str], models: GuidanceModels
) -> str:
    where = f"'{source}'" + (f" (subfolder '{subfolder}')" if subfolder else "")
    lines = [f"Stable Diffusion guidance is unavailable: could not load the {what} from {where}."]
    if tried:
        lines.append("Tried:")
        lines.extend(f"  - {t}" for t in tried)
    lines.append("hew's guidance needs these weights (diffusers format):")
    lines.append(models.describe())
    lines.append(
        "hew reads local copies only (no network at run time). To use a local copy:\n"
        "  1. on a machine with internet, download each model, e.g.\n"
        f"     hf download {DEFAULT_BASE_MODEL} --local-dir MODELS/rv51\n"
        f"     hf download {DEFAULT_VAE} --local-dir MODELS/sd-vae-ft-mse\n"
        f"     hf download {DEFAULT_CONTROLNET} --include '{DEFAULT_CONTROLNET_SUBFOLDER}/*' "
        "--local-dir MODELS/ControlNetMediaPipeFace\n"
        "     and copy MODELS here;\n"
        f"  2. point hew at it: set {ENV_BASE_MODEL}=MODELS/rv51 {ENV_VAE}=MODELS/sd-vae-ft-mse "
        f"{ENV_CONTROLNET}=MODELS/ControlNetMediaPipeFace\n"
        "     (or pass GuidanceModels(base=..., vae=..., controlnet=...) in Python).\n"
        "  Or copy a Hugging Face cache that holds them (HF_HOME) here. Where the hub is "
        f"reachable, {ENV_ALLOW_DOWNLOAD}=1 (GuidanceModels(local_files_only=False)) lets hew "
        "download them into that cache instead."
    )
    return "\n".join(lines)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:300]


def _import_diffusion_libraries() -> tuple[Any, Any]:
    """Import diffusers and transformers, or raise GuidanceUnavailable saying what to install."""
    try:
        diffusers = importlib.import_module("diffusers")
        transformers = importlib.import_module("transformers")
    except ImportError as exc:
        raise GuidanceUnavailable(
            f"Stable Diffusion guidance needs diffusers and transformers ({_first_line(exc)}); "
            "install them with `pip install diffusers transformers accelerate safetensors`."
        ) from exc
    return diffusers, transformers


def _from_pretrained(
    cls,
    what: str,
    source: str,
    subfolder: str | None,
    variants: tuple[str | None, ...],
    models: GuidanceModels,
    dtype: torch.dtype | None,
    extra: dict[str, Any] | None = None,
    check: Callable[[Any], str | None] | None = None,
    revision: str | None = None,
):
    """Load one component, trying the local copy (or cache) first and the hub second.
    ``check`` returns why a loaded object is unusable (None when it is fine); ``revision``
    pins a hub id's commit (a run's recorded one)."""
    tried: list[str] = []
    local_dir = os.path.isdir(os.path.expanduser(source))
    if local_dir:
        source = os.path.expanduser(source)
        if subfolder and not os.path.isdir(os.path.join(source, subfolder)):
            if os.path.isfile(os.path.join(source, "config.json")):
                tried.append(f"no subfolder '{subfolder}' in {source}: using its root")
                subfolder = None
    elif _looks_like_path(source):
        raise GuidanceUnavailable(
            _unavailable_message(what, source, subfolder, [f"no directory {source}"], models)
        )
    if local_dir:
        variants = _local_variants(os.path.join(source, subfolder or ""), variants)
    modes = [True] if (local_dir or _hub_offline(models)) else [True, False]
    for local_only in modes:
        if not local_only and not _hub_reachable():
            tried.append("hub: not reachable from this machine")
            break
        for variant in variants:
            kwargs: dict[str, Any] = {"local_files_only": local_only, **(extra or {})}
            if subfolder:
                kwargs["subfolder"] = subfolder
            if models.cache_dir is not None:
                kwargs["cache_dir"] = models.cache_dir
            if revision is not None and not local_dir:
                kwargs["revision"] = revision
            if variant is not None:
                kwargs["variant"] = variant
            if dtype is not None:
                kwargs["dtype"] = dtype
            place = "local files" if local_only else "hub"
            try:
                with warnings.catch_warnings():
                    # diffusers passes huggingface_hub an argument it deprecated: not the user's
                    warnings.filterwarnings("ignore", message=".*local_dir_use_symlinks")
                    loaded = cls.from_pretrained(source, **kwargs)
            except Exception as exc:  # noqa: BLE001 - every failure becomes one clear message
                tried.append(f"{place}, variant {variant or 'default'}: {_first_line(exc)}")
                continue
            problem = check(loaded) if check is not None else None
            if problem is None:
                return loaded
            tried.append(f"{place}, variant {variant or 'default'}: {problem}")
    raise GuidanceUnavailable(_unavailable_message(what, source, subfolder, tried, models))


def _local_variants(folder: str, variants: tuple[str | None, ...]) -> tuple[str | None, ...]:
    """Those of ``variants`` (None: the default files) whose weight files local ``folder``
    holds: diffusers logs an error for every variant it tries and does not find. All of them
    when it holds none (the loaders then say what is missing)."""
    if len(variants) < 2:
        return variants
    try:
        names = [n for n in os.listdir(folder) if n.endswith((".safetensors", ".bin", ".json"))]
    except OSError:
        return variants

    def held(variant: str | None) -> bool:
        if variant is None:  # model.safetensors, model-00001-of-00002.safetensors
            return any(n.count(".") == 1 and not n.endswith(".json") for n in names)
        return any(f".{variant}." in n or f".{variant}-" in n for n in names)

    found = tuple(v for v in variants if held(v))
    return found or variants


def hide_loading_bars() -> None:
    """No progress bars from huggingface_hub, transformers and diffusers while weights load
    (``--quiet``: a quiet tool prints what the user needs)."""
    diffusers, transformers = _import_diffusion_libraries()
    import huggingface_hub.utils

    huggingface_hub.utils.disable_progress_bars()
    transformers.utils.logging.disable_progress_bar()
    diffusers.utils.logging.disable_progress_bar()


def _check_tokenizer(tokenizer) -> str | None:
    # transformers 5 builds an empty tokenizer, without error, when its files are missing; a
    # byte-level BPE needs at least its 256 byte symbols.
    if len(tokenizer) < 256:
        return f"only {len(tokenizer)} tokens: its vocab.json / merges.txt are missing"
    return None


LOADS = 0
"""How many times this process called :func:`load_components` (read weights from disk): the
batch test counts them per worker."""


def load_components(
    models: GuidanceModels | None = None, dtype: torch.dtype = torch.float32
) -> dict[str, Any]:
    """Load unet, vae, text_encoder, tokenizer, scheduler and controlnet (None when
    ``models.controlnet`` is None) on the CPU in ``dtype``. Raises GuidanceUnavailable, having
    loaded nothing usable, when any of them cannot be had."""
    global LOADS
    LOADS += 1
    models = models or GuidanceModels()
    diffusers, transformers = _import_diffusion_libraries()
    base = models.base
    parts: dict[str, Any] = {}
    parts["tokenizer"] = _from_pretrained(
        transformers.CLIPTokenizer, "tokenizer", base, "tokenizer", (None,), models, None,
        check=_check_tokenizer, revision=models.base_revision,
    )  # fmt: skip
    parts["scheduler"] = _from_pretrained(
        diffusers.DDPMScheduler, "scheduler", base, "scheduler", (None,), models, None,
        revision=models.base_revision,
    )
    # transformers >= 5 "kernelizes" models by default, fetching replacement layers from the hub
    # at run time: never wanted here (offline, frozen encoder run once per prompt).
    version = tuple(int(p) for p in transformers.__version__.split(".")[:2] if p.isdigit())
    text_extra = {"use_kernels": False} if version >= (4, 54) else {}
    parts["text_encoder"] = _from_pretrained(
        transformers.CLIPTextModel, "text encoder", base, "text_encoder", (None, "fp16"), models,
        dtype, text_extra, revision=models.base_revision,
    )  # fmt: skip
    parts["unet"] = _from_pretrained(
        diffusers.UNet2DConditionModel, "UNet", base, "unet", (None, "fp16"), models, dtype,
        revision=models.base_revision,
    )
    if models.vae:
        vae_source, vae_subfolder, vae_revision = models.vae, models.vae_subfolder, \
            models.vae_revision
    else:
        vae_source, vae_subfolder, vae_revision = base, "vae", models.base_revision
    parts["vae"] = _from_pretrained(
        diffusers.AutoencoderKL, "VAE", vae_source, vae_subfolder, (None, "fp16"), models, dtype,
        revision=vae_revision,
    )
    parts["controlnet"] = None
    if models.controlnet is not None:
        # The SD 1.5 MediaPipe-face ControlNet ships only fp16 safetensors: try that variant first.
        parts["controlnet"] = _from_pretrained(
            diffusers.ControlNetModel, "ControlNet", models.controlnet,
            models.controlnet_subfolder, ("fp16", None), models, dtype,
            revision=models.controlnet_revision,
        )  # fmt: skip
    check_components_match(parts, models)
    return parts


def check_components_match(parts: dict[str, Any], models: GuidanceModels) -> None:
    """Refuse components that cannot run together (GuidanceUnavailable naming both models).
    The UNet and the ControlNet read the text encoder's states (cross-attention width), and
    the ControlNet adds one residual per UNet down-block layer and one at the mid block, so
    their latent channels, block channels and layers per block must agree; otherwise the
    first step fails with a bare shape error deep inside diffusers."""
    unet = parts["unet"].config
    base = f"the UNet of {models.base}"
    text = parts.get("text_encoder")
    width = getattr(getattr(text, "config", None), "hidden_size", None)
    if width is not None and width != unet.cross_attention_dim:
        raise GuidanceUnavailable(
            f"the text encoder of {models.base} (hidden_size {width}) does not match {base} "
            f"(cross_attention_dim {unet.cross_attention_dim}): the base model folder is mixed up")
    controlnet = parts.get("controlnet")
    if controlnet is None:
        return

    def value(config, key):
        v = getattr(config, key, None)
        return tuple(v) if isinstance(v, (list, tuple)) else v

    differ = [f"{key} {value(controlnet.config, key)} vs {value(unet, key)}"
              for key in ("cross_attention_dim", "block_out_channels", "layers_per_block",
                          "in_channels")
              if value(controlnet.config, key) != value(unet, key)]
    if differ:
        where = models.controlnet + (f" (subfolder {models.controlnet_subfolder})"
                                     if models.controlnet_subfolder else "")
        raise GuidanceUnavailable(
            f"the ControlNet {where} does not match {base}: {'; '.join(differ)} (ControlNet vs "
            "UNet); use a ControlNet trained for this base model's family (Stable Diffusion 1.5: "
            f"{DEFAULT_CONTROLNET}, subfolder {DEFAULT_CONTROLNET_SUBFOLDER}), or --controlnet "
            "none")
