"""Convolution as one matmul over the kernel's shifted copies of the input (im2col), for XLA on CPU.

XLA:CPU's convolution is slow on small maps with many channels, where the work is mostly reading
the kernel; one matmul over the ``kh * kw`` shifted copies is many times faster there, forward and
backward (figures and their command: ``docs/performance.md``). The copies cost ``kh * kw`` times
the input's memory, which is small on such maps.
The UNet's deeper levels are such maps (at 128x128 px: 16x16 to 2x2 latents); ``ssd_jax.ops.conv_dispatch``'s
dispatch sends them here (``auto`` on CPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def im2col_conv(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], pads: list[tuple[int, int]],
                precision=None, preferred_element_type=None) -> jax.Array:
    """``[B, H, W, Cin]`` * ``[kh, kw, Cin, Cout]`` (HWIO) -> ``[B, Ho, Wo, Cout]``: the convolution
    with ``strides`` and explicit ``pads`` ((top, bottom), (left, right)), no dilation or groups."""
    kh, kw, cin, cout = kernel.shape
    b, h, w, _ = x.shape
    (pt, pb), (pl, pr) = pads
    (sh, sw) = strides
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    ho, wo = (h + pt + pb - kh) // sh + 1, (w + pl + pr - kw) // sw + 1
    if ho < 1 or wo < 1:
        raise ValueError(f"im2col_conv: a {kh}x{kw} kernel does not fit the padded {h + pt + pb}x{w + pl + pr} input")
    shifted = [lax.slice(xp, (0, i, j, 0), (b, i + sh * (ho - 1) + 1, j + sw * (wo - 1) + 1, cin), (1, sh, sw, 1))
               for i in range(kh) for j in range(kw)]
    # channel order (i, j, c) of the concatenation = the row order of the HWIO kernel reshaped
    return lax.dot_general(jnp.concatenate(shifted, axis=-1), kernel.reshape(kh * kw * cin, cout),
                           (((3,), (0,)), ((), ())), precision=precision, preferred_element_type=preferred_element_type)
