"""Winograd 3x3 convolutions (Lavin & Gray 2016), a faster path for XLA on CPU.

A stride-1, padding-1 3x3 convolution computed on ``m x m`` output tiles as
``A^T [(G k G^T) . (B^T d B)] A``: the channel mixing becomes ``(m + 2)^2`` batched matmuls over
the tiles, with 2.25x (F(2x2, 3x3)) or 4x (F(4x4, 3x3)) fewer multiplications than the direct
convolution. Each 2-D transform is two 1-D passes (rows, then columns), each an unrolled sum over
slices of one array (zero coefficients skipped, the +-x interpolation points' shared sums taken
once), stacked into one array, which XLA fuses into one kernel per pass; the output tiles are
placed by one transpose. (Summing each of F4's 36 output taps on its own gave one fusion per tap:
6x the HLO and a 20-30% slower conv. The HLO's size is also what loading a cached executable
costs on XLA:CPU.)
fp32 error against the direct convolution: ~2e-6 (F2) and ~2e-5 (F4) relative to max |y|.

:func:`conv_general_dilated` has the signature of ``jax.lax.conv_general_dilated`` (plus an
``algorithm``), and :func:`dispatch_class` is what ``ssd_jax.layers.conv`` hands to Flax's
``nn.Conv`` (``conv_general_dilated_cls``), so each conv module carries its algorithm (the
modules' ``conv_algorithm`` field, fixed when the module is built and so part of every traced
function). Under ``auto`` on CPU it takes the Winograd path for the large 3x3 stride-1 float32
convolutions, a plain matmul for 1x1 convolutions (XLA:CPU's 1x1 conv kernel-gradient runs ~25x
slower than its forward; the matmul's is as fast), im2col for the other convs on maps of at most
32x32 px with >= 256 channels (``ssd_jax.im2col``), and the direct convolution for everything
else, so params and results keep their shapes and names.
"""

from __future__ import annotations

import contextlib
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .im2col import im2col_conv

# Transform matrices (B^T, G, A^T) for F(m x m, 3 x 3), interpolation points 0, +-1, (+-2), inf.
_MATRICES = {
    2: (np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float64),
        np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float64),
        np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float64)),
    4: (np.array([[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0], [0, -2, -1, 2, 1, 0],
                  [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]], np.float64),
        np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6], [1 / 24, 1 / 12, 1 / 6],
                  [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]], np.float64),
        np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]], np.float64)),
}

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


def _scaled(v: jax.Array, c: float) -> jax.Array:
    return v if c == 1 else (-v if c == -1 else v * np.asarray(c, v.dtype))


def _combine(coefficients, values) -> jax.Array:
    """``sum_i c_i v_i``: zeros skipped, terms of equal ``|c|`` added or subtracted first and then
    multiplied once (``2 (t3 - t1)``, not ``2 t3 - 2 t1``)."""
    groups: dict[float, list] = {}  # |c| -> [c of its first term, sum of its terms over that sign]
    for c, v in zip(coefficients, values):
        if c == 0:
            continue
        if abs(c) not in groups:
            groups[abs(c)] = [c, v]
        else:
            first, acc = groups[abs(c)]
            groups[abs(c)][1] = acc + v if (c > 0) == (first > 0) else acc - v
    out = None
    for first, acc in groups.values():
        if out is None:
            out = _scaled(acc, first)
        elif first in (1, -1):
            out = out + acc if first == 1 else out - acc
        else:
            out = out + _scaled(acc, first)
    return out


def _signed_pairs(vectors: np.ndarray) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Pairs ``(p, q)`` of rows of ``vectors`` equal up to sign in every entry, with both signs
    present (the +-x interpolation points), greedily: ``(p, q, same, opposite)`` with the masks of
    the nonzero entries where ``vectors[q]`` equals ``vectors[p]`` and where it is its negative."""
    pairs, used = [], set()
    for p in range(len(vectors)):
        for q in range(p + 1, len(vectors)):
            if p in used or q in used:
                continue
            nonzero = vectors[p] != 0
            same, opposite = (vectors[p] == vectors[q]) & nonzero, (vectors[p] == -vectors[q]) & nonzero
            if np.array_equal(same | opposite, nonzero | (vectors[q] != 0)) and same.any() and opposite.any():
                pairs.append((p, q, same, opposite))
                used |= {p, q}
    return pairs


def _transform(matrix: np.ndarray, taps: list[jax.Array]) -> list[jax.Array]:
    """``[sum_i matrix[p, i] taps[i] for each row p]`` with the shared sums of Winograd matrices:
    columns ``j, k`` equal up to sign in every row use ``t_j + t_k`` and ``t_j - t_k`` (``A^T``),
    rows ``p, q`` equal up to sign in every column are ``u + v`` and ``u - v`` (``B^T``, ``G``)."""
    matrix = np.asarray(matrix, np.float64)
    column_pairs = _signed_pairs(matrix.T)
    paired = {i for j, k, _, _ in column_pairs for i in (j, k)}
    columns = [(matrix[:, i], taps[i]) for i in range(len(taps)) if i not in paired]
    for j, k, same, opposite in column_pairs:
        columns += [(np.where(same, matrix[:, j], 0), taps[j] + taps[k]),
                    (np.where(opposite, matrix[:, j], 0), taps[j] - taps[k])]
    matrix, taps = np.stack([c for c, _ in columns], 1), [t for _, t in columns]
    rows = {}
    for p, q, same, opposite in _signed_pairs(matrix):
        u, v = _combine(np.where(same, matrix[p], 0), taps), _combine(np.where(opposite, matrix[p], 0), taps)
        rows[p], rows[q] = u + v, u - v
    return [rows[p] if p in rows else _combine(matrix[p], taps) for p in range(len(matrix))]


def _stack_combine(matrix: np.ndarray, taps: list[jax.Array], axis: int) -> jax.Array:
    """``out.take(p, axis) = sum_i matrix[p, i] taps[i]``: one 1-D transform, stacked on ``axis``.
    Fed by slices of one array, each such transform is one XLA fusion."""
    return jnp.stack(_transform(matrix, taps), axis)


def _taps(x: jax.Array, axis: int) -> list[jax.Array]:
    return [lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]


def _transform_2d(matrix: np.ndarray, x: jax.Array) -> jax.Array:
    """``M X M^T`` over the first two axes of ``x``: axis 0, then axis 1 (two fused passes)."""
    return _stack_combine(matrix, _taps(_stack_combine(matrix, _taps(x, 0), 0), 1), 1)


def kernel_transform(kernel: jax.Array, m: int) -> jax.Array:
    """``G k G^T`` per (Cin, Cout): ``[3, 3, Cin, Cout]`` -> ``[(m + 2)^2, Cin, Cout]``, as unrolled
    sums of the taps, rows then columns (an einsum here costs a transpose of the kernel)."""
    return _transform_2d(_MATRICES[m][1], kernel).reshape(-1, *kernel.shape[2:])


def _input_transform(x: jax.Array, m: int) -> tuple[jax.Array, int, int]:
    """``B^T d B`` on the overlapping ``(m + 2) x (m + 2)`` tiles at stride ``m`` of zero-padded
    ``x`` ``[B, H, W, C]``: ``([(m + 2)^2, B * nh * nw, C], nh, nw)``. Rows then columns, each pass
    taking its taps as strided slices (two fused passes, not one per tap)."""
    bt = _MATRICES[m][0]
    b, h, w, c = x.shape
    a, nh, nw = m + 2, -(-h // m), -(-w // m)
    xp = jnp.pad(x, ((0, 0), (1, m * nh + 1 - h), (1, m * nw + 1 - w), (0, 0)))
    rows = _stack_combine(bt, [lax.slice_in_dim(xp, i, i + m * (nh - 1) + 1, m, 1) for i in range(a)], 0)
    full = _stack_combine(bt, [lax.slice_in_dim(rows, j, j + m * (nw - 1) + 1, m, 3) for j in range(a)], 1)
    return full.reshape(a * a, b * nh * nw, c), nh, nw


def _untile(taps: list[list[jax.Array]], m: int, h: int, w: int) -> jax.Array:
    """The transpose of the tiling in ``_input_transform``: tap ``(i, j)`` ``[B, nh, nw, C]`` of
    tile ``(P, Q)`` adds into padded pixel ``(m P + i, m Q + j)``; ``[B, H, W, C]``. Summed per
    phase ``(i mod m, j mod m)`` with whole-tile shifts, then interleaved by a reshape (autodiff's
    transpose of the strided slices is one interior-padded pad per tap, which runs ~10% slower
    through a conv's backward on XLA:CPU)."""
    a = m + 2
    phases = []
    for ri in range(m):
        row = []
        for rj in range(m):
            terms = [jnp.pad(taps[m * di + ri][m * dj + rj], ((0, 0), (di, 1 - di), (dj, 1 - dj), (0, 0)))
                     for di in range(2) for dj in range(2) if m * di + ri < a and m * dj + rj < a]
            row.append(sum(terms[1:], terms[0]))
        phases.append(row)
    return _interleave(phases)[:, 1:1 + h, 1:1 + w]


def _interleave(grid: list[list[jax.Array]]) -> jax.Array:
    """An ``m x m`` grid of ``[B, n1, n2, C]`` arrays -> ``[B, m n1, m n2, C]`` with
    ``out[:, m P + o, m Q + p] = grid[o][p][:, P, Q]`` (a stack and a reshape)."""
    m = len(grid)
    b, n1, n2, c = grid[0][0].shape
    return jnp.stack([jnp.stack(row, 3) for row in grid], 2).reshape(b, m * n1, m * n2, c)


def winograd_conv3x3(x: jax.Array, kernel: jax.Array, m: int = 4) -> jax.Array:
    """``[B, H, W, Cin]`` * ``[3, 3, Cin, Cout]`` (stride 1, zero padding 1) -> ``[B, H, W, Cout]``."""
    at = _MATRICES[m][2]
    a = m + 2
    b, h, w, _ = x.shape
    v, nh, nw = _input_transform(x, m)
    prod = jnp.einsum("tpc,tcd->tpd", v, kernel_transform(kernel, m)).reshape(a, a, b, nh, nw, -1)
    tiles = _transform_2d(at, prod)  # [m, m, B, nh, nw, Cout]: output pixel (m P + i, m Q + j) at [i, j, :, P, Q]
    return tiles.transpose(2, 3, 0, 4, 1, 5).reshape(b, m * nh, m * nw, -1)[:, :h, :w]


def winograd_conv3x3_vjp(x: jax.Array, kernel: jax.Array, dy: jax.Array, m: int = 2) -> tuple[jax.Array, jax.Array]:
    """``(dx, dkernel)`` of ``winograd_conv3x3`` for the output cotangent ``dy`` ``[B, H, W, Cout]``,
    written out: each transform's transpose (rows then columns), the output tiles as a reshape and
    ``_untile``."""
    bt, g, at = _MATRICES[m]
    a = m + 2
    b, h, w, c = x.shape
    v, nh, nw = _input_transform(x, m)
    dyp = jnp.pad(dy, ((0, 0), (0, m * nh - h), (0, m * nw - w), (0, 0))).reshape(b, nh, m, nw, m, -1)
    drows = _stack_combine(at.T, _taps(dyp, 2), 0)  # [a, B, nh, nw, m, Cout]
    dprod = _stack_combine(at.T, _taps(drows, 4), 1).reshape(a * a, b * nh * nw, -1)
    dv = jnp.einsum("tpd,tcd->tpc", dprod, kernel_transform(kernel, m)).reshape(a, a, b, nh, nw, c)
    dd = _transform_2d(bt.T, dv)
    dkernel = _transform_2d(g.T, jnp.einsum("tpc,tpd->tcd", v, dprod).reshape(a, a, c, -1))
    return _untile([_taps(row, 0) for row in _taps(dd, 0)], m, h, w), dkernel.astype(kernel.dtype)


@jax.custom_vjp
def winograd_conv3x3_f4(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """F(4x4, 3x3) forward with the gradient of the F(2x2, 3x3) formulation.

    Both compute the same convolution, so either's vjp is its gradient; F4's backward runs about
    2x slower than F2's on XLA:CPU (its transforms have wider fan-in), so the backward is F2's,
    written out (``winograd_conv3x3_vjp``): inference gets F4's speed, training F2's.
    """
    return winograd_conv3x3(x, kernel, 4)


def _f4_fwd(x, kernel):
    return winograd_conv3x3(x, kernel, 4), (x, kernel)


def _f4_bwd(residuals, dy):
    return winograd_conv3x3_vjp(*residuals, dy, 2)


winograd_conv3x3_f4.defvjp(_f4_fwd, _f4_bwd)


def _rewrites_enabled(algorithm: str) -> bool:
    """Whether convs may leave ``lax.conv`` (Winograd, 1x1 as matmul): never under ``direct``;
    under ``auto`` only on CPU, where XLA's convolutions are the bottleneck; always under the
    forced Winograd algorithms."""
    if algorithm == "direct":
        return False
    return algorithm != "auto" or jax.default_backend() == "cpu"


def _tile(x_shape, kernel_shape, algorithm: str) -> int | None:
    """The Winograd tile for this conv under ``algorithm``, or None for the direct conv."""
    if not _rewrites_enabled(algorithm):
        return None
    if algorithm in ("winograd2", "winograd4"):
        return int(algorithm[-1])
    # auto on CPU: for convs big enough to gain
    _, h, w, c = x_shape
    if c < 64 or h * w < 32 * 32:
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
    CPU the other convs on small maps as im2col (``ssd_jax.im2col``). ``algorithm``: one of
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
