"""Tiny random diffusers / transformers models saved in the layout of the real weights (base
model with subfolders, a separate VAE, the ControlNet in ``diffusion_sd15`` as fp16-variant
files), so tests load them through the same ``SDSGuidance.from_pretrained`` path as real
weights. Shared by the guidance and pipeline tests."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from hew.guidance import weights


def bytes_to_unicode() -> list[str]:
    """CLIP's (GPT-2's) byte-to-printable-character table, in byte order."""
    bs = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1)]
    bs += list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    extra = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + extra)
            extra += 1
    return [chr(c) for c in cs]


def write_tiny_clip_tokenizer(folder) -> int:
    """A CLIP BPE tokenizer over single bytes plus a few merges; returns the vocabulary size."""
    folder.mkdir(parents=True)
    chars = bytes_to_unicode()
    merges = [("a", "n</w>"), ("t", "h"), ("th", "e</w>"), ("o", "n</w>"), ("v", "i")]
    vocab: dict[str, int] = {}
    for token in chars + [c + "</w>" for c in chars] + [a + b for a, b in merges]:
        vocab[token] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "".join(f"{a} {b}\n" for a, b in merges))
    config = {
        "tokenizer_class": "CLIPTokenizer",
        "model_max_length": 77,
        "bos_token": "<|startoftext|>",
        "eos_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>",
        "pad_token": "<|endoftext|>",
    }
    (folder / "tokenizer_config.json").write_text(json.dumps(config))
    return len(vocab)


TINY_BLOCKS = {"block_out_channels": (32, 64), "layers_per_block": 1, "norm_num_groups": 32}


def write_tiny_controlnet(folder: Path, **changes) -> str:
    """A tiny ControlNet matching ``build_tiny_models``' UNet, saved as ``folder/diffusion_sd15``
    (fp16 variant files); ``changes`` override its config (a mismatched one for tests)."""
    diffusers, _ = weights._import_diffusion_libraries()
    config = {"in_channels": 4, "cross_attention_dim": 32, "attention_head_dim": 4,
              "down_block_types": ("DownBlock2D", "CrossAttnDownBlock2D"),
              "conditioning_embedding_out_channels": (16, 32), **TINY_BLOCKS, **changes}
    controlnet = diffusers.ControlNetModel(**config)
    # A fresh ControlNet's output convolutions are zero (it starts as a no-op); give them weights,
    # as a trained one has, so that the condition reaches the UNet.
    with torch.no_grad():
        for param in controlnet.parameters():
            if not param.any():
                param.normal_(0.0, 0.2)
    controlnet.save_pretrained(Path(folder) / "diffusion_sd15", variant="fp16")
    return str(folder)


def build_tiny_models(root: Path) -> dict[str, str]:
    """Write tiny random SD-like models under ``root``; returns {"base", "vae", "controlnet"}
    directory paths (the guidance runs at 32 px: UNet sample size 16, VAE scale 2)."""
    root = Path(root)
    diffusers, transformers = weights._import_diffusion_libraries()
    torch.manual_seed(1234)
    vocab_size = write_tiny_clip_tokenizer(root / "base" / "tokenizer")
    text_config = transformers.CLIPTextConfig(
        hidden_size=32, intermediate_size=37, num_attention_heads=4, num_hidden_layers=2,
        vocab_size=vocab_size, max_position_embeddings=77, bos_token_id=vocab_size - 2,
        eos_token_id=vocab_size - 1, pad_token_id=vocab_size - 1,
    )  # fmt: skip
    transformers.CLIPTextModel(text_config).save_pretrained(root / "base" / "text_encoder")
    blocks = TINY_BLOCKS
    unet = diffusers.UNet2DConditionModel(
        sample_size=16, in_channels=4, out_channels=4, cross_attention_dim=32,
        attention_head_dim=4, down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"), **blocks,
    )  # fmt: skip
    unet.save_pretrained(root / "base" / "unet")
    diffusers.DDIMScheduler(
        num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
        beta_schedule="scaled_linear", clip_sample=False, set_alpha_to_one=False,
    ).save_pretrained(root / "base" / "scheduler")  # fmt: skip
    # a VAE of scale 2 to match the ControlNet's two-stage conditioning embedding
    diffusers.AutoencoderKL(
        in_channels=3, out_channels=3, latent_channels=4, sample_size=32,
        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
        **blocks,
    ).save_pretrained(root / "vae")  # fmt: skip
    write_tiny_controlnet(root / "controlnet")
    return {
        "base": str(root / "base"),
        "vae": str(root / "vae"),
        "controlnet": str(root / "controlnet"),
    }


