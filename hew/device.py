"""Warp initialisation and device selection, shared by every module of hew."""

from __future__ import annotations

import contextlib
import os

import warp as wp

from hew.errors import HewError

_initialised = False

# Warp logs its start-up banner and every module load at INFO on stdout, which would bury a
# command's own output (JSON above all). Keep warnings; HEW_WARP_VERBOSE=1 restores the log.
if os.environ.get("HEW_WARP_VERBOSE", "") in ("", "0"):
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


# What Warp's native start-up writes to stderr that a user of hew does not need: on a machine
# without a GPU every command would begin with it (a CUDA device asked for is refused by
# resolve_device with the devices there are).
_WARP_NOISE = ("Could not find or load the NVIDIA CUDA driver",)


def init_warp() -> None:
    """Initialise Warp once (kernels compile lazily, cached under ``WARP_CACHE_PATH``)."""
    global _initialised
    if not _initialised:
        with native_stderr_without(_WARP_NOISE):
            wp.init()
        _initialised = True


@contextlib.contextmanager
def native_stderr_without(drop: tuple[str, ...]):
    """Inside the block, what is written to file descriptor 2 (native libraries print there,
    past ``sys.stderr``) is held back; after it, passed on less the lines containing any of
    ``drop``."""
    import sys
    import tempfile

    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2 (an embedded interpreter): nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            held.seek(0)
            text = held.read().decode(errors="replace")
            sys.stderr.write("".join(line for line in text.splitlines(keepends=True)
                                     if not any(d in line for d in drop)))
            sys.stderr.flush()


def resolve_device(device: str | wp.Device | None = None) -> wp.Device:
    """Return a Warp device: the given one, else CUDA when present, else CPU.

    Raises ValueError naming the available devices when the request cannot be met.
    """
    init_warp()
    if device is None:
        return wp.get_device("cuda:0" if wp.get_cuda_device_count() > 0 else "cpu")
    if isinstance(device, wp.Device):
        return device
    name = str(device)
    if name == "cuda":
        name = "cuda:0"
    try:
        return wp.get_device(name)
    except Exception as exc:  # Warp raises a bare RuntimeError for unknown devices
        available = ", ".join(d.alias for d in wp.get_devices())
        raise ValueError(f"unknown device {device!r}; available: {available}") from exc


def devices_to_test() -> list[str]:
    """Devices every test runs on: CPU always, the first CUDA device when present."""
    init_warp()
    return ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


class DeviceError(HewError, ValueError):
    """A device that this machine's Warp or torch build cannot run on."""


def torch_device(device=None):
    """The torch device matching ``resolve_device(device)`` (e.g. ``torch.device("cuda:0")``):
    the one mapping from hew's device names to torch's. With ``device`` None: CUDA when both
    Warp and torch have it, else the CPU. DeviceError when a CUDA device is asked for and
    torch is a CPU build (the tensors and the Warp kernels must share the device)."""
    import torch

    if device is None:
        init_warp()
        cuda = wp.get_cuda_device_count() > 0 and torch.cuda.is_available()
        return torch.device("cuda:0" if cuda else "cpu")
    wdev = resolve_device(device)
    if wdev.is_cuda and not torch.cuda.is_available():
        raise DeviceError(f"device {wdev.alias} needs a CUDA build of torch (this one is a CPU "
                          "build); install the CUDA build for this machine from pytorch.org, "
                          "or pass --device cpu")
    return torch.device(wdev.alias)


def warp_alias(device) -> str:
    """The Warp name (``"cpu"``, ``"cuda:N"``) of a torch device, a tensor's device or a device
    name; torch's ``"cuda"`` without an index is ``"cuda:0"``."""
    import torch

    dev = torch.device(getattr(device, "device", device))
    return "cpu" if dev.type == "cpu" else f"{dev.type}:{dev.index or 0}"


# --------------------------------------------------------------------------------------------
# torch <-> Warp bridge: kernels launched on torch tensors, in torch's stream order


def warp_device_of(t) -> wp.Device:
    """The Warp device of a torch tensor."""
    init_warp()
    return wp.device_from_torch(t.device)


def torch_stream_scope(t):
    """Run Warp launches on torch's current stream so they order with torch's own work."""
    if t.is_cuda:
        return wp.ScopedStream(wp.stream_from_torch(t.device), sync_enter=False)
    return contextlib.nullcontext()


def warp_view(t, dtype=None):
    """A zero-copy Warp array of a torch tensor (None passes through), without gradient."""
    if t is None:
        return None
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


# --------------------------------------------------------------------------------------------
# Host data on the GPU without stalling it: a copy from pageable host memory waits for the
# stream to drain (so would every Python-side constant built per call); these do not.

_CONSTANTS: dict = {}


def device_constant(name, device, build):
    """``build()`` made once per ``(name, device)`` and kept (lookup tables, index maps). The
    name must identify the content (include any parameters it depends on)."""
    key = (name, str(device))
    if key not in _CONSTANTS:
        _CONSTANTS[key] = build()
    return _CONSTANTS[key]


def to_device(value, device, dtype=None):
    """``value`` (a tensor, numpy array, sequence or scalar) as a torch tensor on ``device``.
    Host data bound for a GPU goes through pinned memory with a non-blocking copy, so the host
    does not wait for the GPU's queue; a tensor already there is returned as it is (cast to
    ``dtype`` if given)."""
    import numpy as np
    import torch

    device = torch.device(device)
    if torch.is_tensor(value) and value.device == device:
        return value if dtype is None else value.to(dtype)
    t = value if torch.is_tensor(value) else torch.as_tensor(
        np.asarray(value) if not isinstance(value, (int, float, bool)) else value)
    if dtype is not None:
        t = t.to(dtype)
    if device.type == "cuda" and t.device.type == "cpu":
        return t.pin_memory().to(device, non_blocking=True)
    return t.to(device)
