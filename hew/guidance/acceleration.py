"""Making the guidance fast: torch.compile where it works, a fused NHWC group norm, fused QKV
projections, and CUDA graph capture and replay of the UNet calls.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import importlib.util
import warnings
from collections.abc import Callable
from typing import Any

import torch

from hew.guidance.weights import _first_line

# --------------------------------------------------------------------------------------------
# The guidance


def _triton_available() -> bool:
    return importlib.util.find_spec("triton") is not None


def _on_by_default(value: bool | None, device: torch.device) -> bool:
    """A CUDA speed option's effective value: None means on for CUDA with Triton."""
    if value is None:
        return device.type == "cuda" and _triton_available()
    return bool(value)


class CompiledOrEager:
    """``torch.compile(fn)`` that falls back to ``fn`` when its first call fails to compile
    (no working Triton or C compiler, an unsupported GPU, a graph break Dynamo cannot handle):
    a warning names the network and the error, and the step goes on uncompiled. A first call
    with autograd first runs a trial forward and backward (AOTAutograd compiles the backward
    only when it is first needed), so a failing backward compile falls back too instead of
    breaking the step's backward. Errors after a first successful call propagate."""

    # Inductor options: 1x1 convolutions as matmuls (diffusers' advice for SD; a few per cent
    # of a step, docs/benchmarks.md)
    OPTIONS = {"conv_1x1_as_mm": True}

    def __init__(self, fn: Callable[..., Any], name: str) -> None:
        self.fn, self.name = fn, name
        self.compiled: Callable[..., Any] | None = torch.compile(fn, options=self.OPTIONS)
        self._proven = False

    def __call__(self, *args, **kwargs):
        if self.compiled is None:
            return self.fn(*args, **kwargs)
        if self._proven:
            return self.compiled(*args, **kwargs)
        try:
            if torch.is_grad_enabled():
                self._trial_backward(args, kwargs)
            out = self.compiled(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - any compile failure: run uncompiled
            warnings.warn(
                f"torch.compile of the {self.name} failed ({type(exc).__name__}: "
                f"{_first_line(exc)}); running it uncompiled (set sds_config.compile / "
                "compile_vae to false to skip the attempt)",
                RuntimeWarning,
                stacklevel=2,
            )
            self.compiled = None
            return self.fn(*args, **kwargs)
        self._proven = True
        return out

    def _trial_backward(self, args: tuple, kwargs: dict) -> None:
        """One forward and a backward of zeros, discarded, so the backward compiles here (a
        compiled backward may run only once per forward: Inductor donates its buffers, so it
        cannot be tried on the caller's graph and kept for the caller's backward)."""
        out = self.compiled(*args, **kwargs)
        inputs = [a for a in args if isinstance(a, torch.Tensor) and a.requires_grad]
        outputs = [o for o in (out if isinstance(out, (tuple, list)) else (out,))
                   if isinstance(o, torch.Tensor) and o.requires_grad]
        if inputs and outputs:
            torch.autograd.grad(outputs, inputs, [torch.zeros_like(o) for o in outputs],
                                allow_unused=True)


def group_norm_nhwc(
    x: torch.Tensor, groups: int, weight: torch.Tensor | None, bias: torch.Tensor | None,
    eps: float
) -> torch.Tensor:
    """F.group_norm of x [N, C, H, W] (or [N, C, L]) computed on its channels-last view, so a
    channels_last x stays channels_last without a copy: Inductor lowers F.group_norm through
    an [N, G, C/G, H W] reshape, which for channels_last memory is a copy, and the backward
    then hands NCHW gradients to cuDNN's channels_last convolution backward, which copies them
    back (docs/benchmarks.md has the cost). Statistics in float32 (or
    the input's wider type)."""
    n, c = x.shape[:2]
    last = (0, *range(2, x.ndim), 1)  # channels last: a view of channels_last memory
    xl = x.permute(last)
    xg = xl.reshape(n, -1, groups, c // groups)
    xg = xg.to(torch.promote_types(x.dtype, torch.float32))
    var, mean = torch.var_mean(xg, dim=(1, 3), keepdim=True, correction=0)
    y = ((xg - mean) * torch.rsqrt(var + eps)).to(x.dtype).reshape(xl.shape)
    y = y.permute((0, x.ndim - 1, *range(1, x.ndim - 1)))
    shape = (1, c) + (1,) * (x.ndim - 2)
    if weight is not None:
        y = y * weight.view(shape)
    if bias is not None:
        y = y + bias.view(shape)
    return y


class GroupNormNHWC(torch.nn.GroupNorm):
    """torch.nn.GroupNorm through group_norm_nhwc (same parameters and state dict)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return group_norm_nhwc(x, self.num_groups, self.weight, self.bias, self.eps)


def use_group_norm_nhwc(module: torch.nn.Module) -> None:
    """Switch every torch.nn.GroupNorm inside ``module`` to GroupNormNHWC in place (the class
    only: parameters stay)."""
    for m in module.modules():
        if type(m) is torch.nn.GroupNorm:
            m.__class__ = GroupNormNHWC


def _fuse_qkv(module) -> None:
    """One q/k/v matmul per self-attention of a diffusers model (once; None and models
    diffusers cannot fuse, e.g. with added K/V projections, stay as they are)."""
    if module is None or not hasattr(module, "fuse_qkv_projections"):
        return
    if getattr(module, "original_attn_processors", None) is not None:
        return  # fused already
    with contextlib.suppress(ValueError):
        module.fuse_qkv_projections()


class CapturedCall:
    """``fn(*args)`` captured once as a CUDA graph on static copies of its tensor arguments
    (None passes through); calling copies new arguments of the same shapes and dtypes in,
    replays, and returns the static output. The output is overwritten by the next call: use
    or copy it first. Capture under the caller's grad mode (e.g. ``torch.no_grad``)."""

    def __init__(self, fn: Callable[..., torch.Tensor], args: tuple, warmup: int = 2) -> None:
        self.static = tuple(None if a is None else a.detach().clone() for a in args)
        # warm up on a side stream (lazy initialisation, cuDNN autotuning) before capturing
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(warmup):
                fn(*self.static)
        torch.cuda.current_stream().wait_stream(side)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.output = fn(*self.static)

    def __call__(self, *args) -> torch.Tensor:
        for static, a in zip(self.static, args, strict=True):
            if static is not None:
                static.copy_(a)
        self.graph.replay()
        return self.output


def _graph_key(args: tuple) -> tuple:
    return tuple(None if a is None else (tuple(a.shape), a.dtype) for a in args)
