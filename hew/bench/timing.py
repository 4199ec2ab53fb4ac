"""Timers for the benchmarks: median wall time, per-kernel times and device busy time."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch
import warp as wp

# --------------------------------------------------------------------------------------------
# Timing and the report


def median_ms(fn: Callable[[], object], sync: Callable[[], None] | None = None,
              repeats: int = 10, warmup: int = 0, *, host: bool = False) -> float:
    """The median wall time of ``fn()`` in milliseconds over ``repeats`` calls, after
    ``warmup`` calls that are not counted (compiles, captures, caches). Each timed call sits
    between two ``sync()`` calls (e.g. :func:`device_sync`), so it holds the call's whole
    device work and none of the previous call's. With ``host`` the clock stops when ``fn``
    returns, before the second ``sync()``: the host's time to issue the call's work (on a
    device with an empty queue at the start), not the device's to run it. The one timer of
    ``hew bench`` and ``bench/*.py``."""
    sync = sync or (lambda: None)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        t1 = time.perf_counter()
        sync()
        times.append(((t1 if host else time.perf_counter()) - t0) * 1e3)
    return statistics.median(times)


def throughput_ms(fn: Callable[[], object], sync: Callable[[], None], count: int) -> float:
    """Milliseconds per call of ``count`` calls issued back to back and synchronised once
    (the host issues the next call while the device runs this one)."""
    sync()
    t0 = time.perf_counter()
    for _ in range(count):
        fn()
    sync()
    return (time.perf_counter() - t0) * 1e3 / count


def device_sync(device) -> Callable[[], None]:
    """A ``sync()`` for :func:`median_ms` that waits for ``device``'s work, Warp's and torch's
    (a ``wp.Device``, a ``torch.device`` or a name); does nothing on the CPU."""
    from hew.device import warp_alias

    name = device.alias if isinstance(device, wp.Device) else warp_alias(device)
    if name == "cpu":
        return lambda: None

    def sync() -> None:
        wp.synchronize_device(name)
        if torch.cuda.is_available():
            torch.cuda.synchronize(torch.device(name))

    return sync


def kernel_times_us(fn: Callable[[], None], repeats: int = 10) -> dict[str, float]:
    """GPU time of every kernel ``fn`` launches (Warp's CUDA event timing; CUDA only), in
    microseconds: per kernel name, the median over ``repeats`` calls of its summed launches.
    The events serialise launches a little, so the sum exceeds a graph replay's time."""
    per_call: list[dict[str, float]] = []
    for _ in range(max(1, min(repeats, 10))):
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        fn()
        totals: dict[str, float] = {}
        for r in wp.timing_end():
            name = r.name.split("(")[0].strip()
            totals[name] = totals.get(name, 0.0) + r.elapsed * 1e3
        per_call.append(totals)
    names = sorted({k for t in per_call for k in t})
    return {k: statistics.median(t.get(k, 0.0) for t in per_call) for k in names}


def device_busy_ms(fn: Callable[[], None], repeats: int) -> float | None:
    """GPU busy time of one ``fn()`` in milliseconds: the union of the intervals in which any
    kernel, copy or memset of ``repeats`` calls runs (torch.profiler's CUDA activity), divided
    by ``repeats``. Unlike a wall-clock time it does not depend on how fast the host issues the
    work, so runs on hosts of different speeds compare, and beside the wall time it tells a
    host-bound loop from a GPU-bound one. None without CUDA."""
    if not torch.cuda.is_available():
        return None
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(repeats):
            fn()
        torch.cuda.synchronize()
    spans = sorted(
        (e.time_range.start, e.time_range.end)
        for e in prof.events()
        if e.device_type == torch.autograd.DeviceType.CUDA
    )
    if not spans:
        return None
    busy, start, end = 0.0, spans[0][0], spans[0][1]
    for a, b in spans[1:]:
        if a > end:
            busy += end - start
            start, end = a, b
        else:
            end = max(end, b)
    busy += end - start
    return busy / repeats / 1e3  # time_range is in microseconds
