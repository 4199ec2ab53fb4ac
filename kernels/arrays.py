"""Element-wise array kernels shared by the engine (generic over dtype, tape-differentiable)."""

from typing import Any

import warp as wp


@wp.kernel
def accumulate(src: wp.array(dtype=Any), dst: wp.array(dtype=Any)):
    """dst += src."""
    i = wp.tid()
    dst[i] = dst[i] + src[i]


@wp.kernel
def add_arrays(a: wp.array(dtype=Any), b: wp.array(dtype=Any), out: wp.array(dtype=Any)):
    """out = a + b."""
    i = wp.tid()
    out[i] = a[i] + b[i]
