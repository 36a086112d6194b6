"""Which algorithm computes each convolution: the one place every conv module's choice is made.

:func:`conv_general_dilated` has the signature of ``jax.lax.conv_general_dilated`` (plus an
``algorithm``), and :func:`dispatch_class` is what ``ssd_jax.models.layers.conv`` hands to Flax's
``nn.Conv`` (``conv_general_dilated_cls``), so each conv module carries its algorithm (the
modules' ``conv_algorithm`` field, fixed when the module is built and so part of every traced
function). Under ``auto`` on CPU it takes the Winograd path (:mod:`ssd_jax.ops.winograd`) for the
large 3x3 stride-1 float32 convolutions (at least ``WINOGRAD_MIN_CHANNELS`` input channels, maps of
at least ``WINOGRAD_MIN_TILES`` 4x4 tiles), a plain matmul for 1x1 convolutions (XLA:CPU's 1x1 conv
kernel-gradient runs ~25x slower than its forward; the matmul's is as fast), im2col
(:mod:`ssd_jax.ops.im2col`) for the other convs on maps of at most 32x32 px with >= 256 channels,
and the direct convolution for everything else, so params and results keep their shapes and names.
"""

from __future__ import annotations

import contextlib
import os

import jax
import jax.numpy as jnp
from jax import lax

from .im2col import im2col_conv
from .winograd import winograd_conv3x3, winograd_conv3x3_f4

ALGORITHMS = ("auto", "direct", "winograd2", "winograd4")
ENV = "SSD_JAX_CONV"  # overrides the default algorithm ("auto")


def check_algorithm(name: str) -> str:
    if name not in ALGORITHMS:
        raise ValueError(f"conv algorithm must be one of {ALGORITHMS}, got {name!r}")
    return name


_default = check_algorithm(os.environ.get(ENV, "auto"))


def set_conv_algorithm(name: str) -> None:
    """Set the default algorithm of the modules built afterwards: ``auto`` (on CPU: Winograd for
    large fp32 3x3 convs, a matmul for 1x1 convs, im2col for small maps; direct elsewhere),
    ``direct`` (always ``lax.conv``), ``winograd2`` or ``winograd4`` (every eligible 3x3 conv, 1x1
    as matmuls). A module keeps the algorithm it was built with (its ``conv_algorithm`` field,
    part of the traced function), so this never changes a model already built or traced."""
    global _default
    _default = check_algorithm(name)


def conv_algorithm() -> str:
    """The default algorithm of modules built now (``SSD_JAX_CONV``, or ``set_conv_algorithm``'s)."""
    return _default


@contextlib.contextmanager
def conv_algorithm_scope(name: str):
    """Build modules with another default algorithm inside the ``with`` block (e.g. ``direct``
    for a reference); calls of :func:`conv_general_dilated` without ``algorithm`` follow it too."""
    before = _default
    set_conv_algorithm(name)
    try:
        yield
    finally:
        set_conv_algorithm(before)


class ConvDispatch:
    """Flax's ``conv_general_dilated_cls``: instances call :func:`conv_general_dilated` with the
    class's ``algorithm`` (one class per algorithm, :func:`dispatch_class`)."""

    algorithm = "auto"

    def __call__(self, *args, **kwargs):
        return conv_general_dilated(*args, algorithm=self.algorithm, **kwargs)


_DISPATCH = {name: type(f"ConvDispatch_{name}", (ConvDispatch,), {"algorithm": name}) for name in ALGORITHMS}


def dispatch_class(algorithm: str) -> type[ConvDispatch]:
    """The ``conv_general_dilated_cls`` for ``nn.Conv`` that convolves with ``algorithm``."""
    return _DISPATCH[check_algorithm(algorithm)]


def _rewrites_enabled(algorithm: str) -> bool:
    """Whether convs may leave ``lax.conv`` (Winograd, 1x1 as matmul): never under ``direct``;
    under ``auto`` only on CPU, where XLA's convolutions are the bottleneck; always under the
    forced Winograd algorithms."""
    if algorithm == "direct":
        return False
    return algorithm != "auto" or jax.default_backend() == "cpu"


# ``auto`` on CPU: F(4x4, 3x3) for 3x3 convs with at least this many input channels, on maps of at
# least this many 4x4 output tiles (a 32x24 map: 48); on fewer tiles the transformed kernel is read
# for too little work (docs/performance.md).
WINOGRAD_MIN_CHANNELS = 64
WINOGRAD_MIN_TILES = 48


def _tile(x_shape, kernel_shape, algorithm: str) -> int | None:
    """The Winograd tile for this conv under ``algorithm``, or None for the direct conv."""
    if not _rewrites_enabled(algorithm):
        return None
    if algorithm in ("winograd2", "winograd4"):
        return int(algorithm[-1])
    # auto on CPU: for convs big enough to gain
    _, h, w, c = x_shape
    tiles = -(-h // 4) * -(-w // 4)
    if c < WINOGRAD_MIN_CHANNELS or tiles < WINOGRAD_MIN_TILES:
        return None
    return 4


SMALL_MAP_PIXELS = 32 * 32  # up to this many input pixels ...
SMALL_MAP_MIN_CHANNELS = 256  # ... and at least this many input channels, ``auto`` on CPU uses im2col


def _small_map(x_shape, algorithm: str) -> bool:
    """Whether a conv not taken by Winograd goes to ``im2col_conv``: ``auto`` on CPU, input maps of
    at most ``SMALL_MAP_PIXELS`` with at least ``SMALL_MAP_MIN_CHANNELS`` channels, where reading
    the kernel is the work (larger maps with few channels, e.g. 128x128 x 3, measured faster with
    XLA's conv; with all convs of <= 32x32 px on im2col, the demo's tiny model trained ~30% slower)."""
    _, h, w, c = x_shape
    return algorithm == "auto" and _rewrites_enabled(algorithm) and h * w <= SMALL_MAP_PIXELS and c >= SMALL_MAP_MIN_CHANNELS


def pointwise_conv(x: jax.Array, kernel: jax.Array, precision=None, preferred_element_type=None) -> jax.Array:
    """A 1x1 stride-1 convolution as a matmul: ``[B, H, W, Cin]`` * ``[1, 1, Cin, Cout]`` ->
    ``[B, H, W, Cout]``."""
    return lax.dot_general(x, kernel[0, 0], (((x.ndim - 1,), (0,)), ((), ())), precision=precision,
                           preferred_element_type=preferred_element_type)


def _plain_nhwc(lhs, rhs, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count,
                batch_group_count) -> bool:
    """No dilation, no groups, NHWC / HWIO layout (any stride)."""
    if rhs.ndim != 4 or feature_group_count != 1 or batch_group_count != 1:
        return False
    if not all(d in (None, 1, (1, 1)) for d in (lhs_dilation, rhs_dilation)):
        return False
    nhwc = lax.conv_dimension_numbers(lhs.shape, rhs.shape, ("NHWC", "HWIO", "NHWC"))
    return lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers) == nhwc


def _pads(padding) -> list[tuple[int, int]] | None:
    """Explicit padding pairs, or None for a string padding."""
    return None if isinstance(padding, str) else [tuple(p) for p in padding]


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, batch_group_count=1, precision=None,
                         preferred_element_type=None, algorithm: str | None = None):
    """``jax.lax.conv_general_dilated``, with the Winograd path for eligible 3x3 convs and a
    matmul for 1x1 convs (``auto`` on CPU, or any ``winograd*`` algorithm), and under ``auto`` on
    CPU the other convs on small maps as im2col (``ssd_jax.ops.im2col``). ``algorithm``: one of
    ``ALGORITHMS``; None: the default (:func:`conv_algorithm`) at the time of the call."""
    algorithm = _default if algorithm is None else check_algorithm(algorithm)
    plain_strided = _plain_nhwc(lhs, rhs, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count,
                                batch_group_count)
    plain = plain_strided and tuple(window_strides) == (1, 1)
    pads = _pads(padding)
    unpadded = isinstance(padding, str) or pads == [(0, 0), (0, 0)]
    if plain and tuple(rhs.shape[:2]) == (1, 1) and unpadded and _rewrites_enabled(algorithm):
        return pointwise_conv(lhs, rhs, precision, preferred_element_type)
    eligible = (plain and pads == [(1, 1), (1, 1)] and tuple(rhs.shape[:2]) == (3, 3)
                and lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32)
    tile = _tile(lhs.shape, rhs.shape, algorithm) if eligible else None
    if tile == 4:
        return winograd_conv3x3_f4(lhs, rhs)
    if tile == 2:
        return winograd_conv3x3(lhs, rhs, 2)
    if plain_strided and pads is not None and _small_map(lhs.shape, algorithm):
        return im2col_conv(lhs, rhs, tuple(window_strides), pads, precision, preferred_element_type)
    return lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
                                    rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                    feature_group_count=feature_group_count, batch_group_count=batch_group_count,
                                    precision=precision, preferred_element_type=preferred_element_type)
