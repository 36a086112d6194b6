"""Winograd 3x3 convolutions (Lavin & Gray 2016), a faster path for XLA on CPU.

A stride-1, padding-1 3x3 convolution computed on ``m x m`` output tiles as
``A^T [(G k G^T) . (B^T d B)] A``: the channel mixing becomes ``(m + 2)^2`` batched matmuls over
the tiles, with 2.25x (F(2x2, 3x3)) or 4x (F(4x4, 3x3)) fewer multiplications than the direct
convolution. Each 2-D transform is two 1-D passes (rows, then columns), each an unrolled sum over
slices of one array (zero coefficients skipped, the +-x interpolation points' shared sums taken
once), stacked into one array, which XLA fuses into one kernel per pass; the output tiles are
placed by one transpose. fp32 error against the direct convolution: ~2e-6 (F2) and ~2e-5 (F4)
relative to max |y|. Which convs take this path: :mod:`ssd_jax.ops.conv_dispatch`; why and what it
bought: ``docs/performance.md``.
"""


from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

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
    with jax.named_scope("winograd_kernel_transform"):
        return _transform_2d(_MATRICES[m][1], kernel).reshape(-1, *kernel.shape[2:])


def _kernel_transform_transpose(dtransformed: jax.Array, m: int) -> jax.Array:
    """The transpose of :func:`kernel_transform`, ``G^T dK G``: ``[(m + 2)^2, Cin, Cout]`` ->
    ``[3, 3, Cin, Cout]`` (the kernel's gradient from the transformed kernel's)."""
    return _transform_2d(_MATRICES[m][1].T, dtransformed.reshape(m + 2, m + 2, *dtransformed.shape[1:]))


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
    return _winograd_from_transformed(x, kernel_transform(kernel, m), m)


def _winograd_from_transformed(x: jax.Array, transformed: jax.Array, m: int) -> jax.Array:
    """:func:`winograd_conv3x3` with the kernel already transformed, ``[(m + 2)^2, Cin, Cout]``."""
    at = _MATRICES[m][2]
    a = m + 2
    b, h, w, _ = x.shape
    v, nh, nw = _input_transform(x, m)
    prod = jnp.einsum("tpc,tcd->tpd", v, transformed).reshape(a, a, b, nh, nw, -1)
    tiles = _transform_2d(at, prod)  # [m, m, B, nh, nw, Cout]: output pixel (m P + i, m Q + j) at [i, j, :, P, Q]
    return tiles.transpose(2, 3, 0, 4, 1, 5).reshape(b, m * nh, m * nw, -1)[:, :h, :w]


def winograd_conv3x3_vjp(x: jax.Array, kernel: jax.Array, dy: jax.Array, m: int = 2) -> tuple[jax.Array, jax.Array]:
    """``(dx, dkernel)`` of ``winograd_conv3x3(x, kernel, m)`` for the output cotangent ``dy``
    ``[B, H, W, Cout]``, written out: each transform's transpose (rows then columns), the output tiles as a reshape and
    ``_untile``."""
    dx, dtransformed = _winograd_vjp_transformed(x, kernel_transform(kernel, m), dy, m)
    return dx, _kernel_transform_transpose(dtransformed, m).astype(kernel.dtype)


def _winograd_vjp_transformed(x: jax.Array, transformed: jax.Array, dy: jax.Array, m: int) -> tuple[jax.Array, jax.Array]:
    """``(dx, dtransformed [(m + 2)^2, Cin, Cout])`` of :func:`_winograd_from_transformed`."""
    bt, _, at = _MATRICES[m]
    a = m + 2
    b, h, w, c = x.shape
    v, nh, nw = _input_transform(x, m)
    dyp = jnp.pad(dy, ((0, 0), (0, m * nh - h), (0, m * nw - w), (0, 0))).reshape(b, nh, m, nw, m, -1)
    drows = _stack_combine(at.T, _taps(dyp, 2), 0)  # [a, B, nh, nw, m, Cout]
    dprod = _stack_combine(at.T, _taps(drows, 4), 1).reshape(a * a, b * nh * nw, -1)
    dv = jnp.einsum("tpd,tcd->tpc", dprod, transformed).reshape(a, a, b, nh, nw, c)
    dd = _transform_2d(bt.T, dv)
    dtransformed = jnp.einsum("tpc,tpd->tcd", v, dprod).astype(transformed.dtype)
    return _untile([_taps(row, 0) for row in _taps(dd, 0)], m, h, w), dtransformed


def winograd_conv3x3_f4(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """F(4x4, 3x3) with its backward written out (``winograd_conv3x3_vjp``'s steps, m = 4): the
    same gradient as autodiff of these transforms, faster through XLA:CPU (see ``_untile``).

    The transformed kernel ``G k G^T`` is computed outside the conv and is what its backward keeps
    (not ``k``), so the backward does not transform the kernel again. It depends on the weights
    alone: in a loop over fixed weights (Marigold-DC's guided steps) XLA computes it once, before
    the loop, unless a rematerialised block recomputes it (docs/baselines.md).

    F4's own backward rather than one through F2's transforms: with XLA's default YNNPACK fusions,
    which every back-propagating entry point runs with (``ssd_jax.runtime.xla_cpu_flags``), it is
    the faster of the two (figures and how they were measured: docs/performance.md).
    """
    return _f4_transformed(x, _kernel_transform_f4(kernel))


@jax.custom_vjp
def _kernel_transform_f4(kernel: jax.Array) -> jax.Array:
    """:func:`kernel_transform` at m = 4, with :func:`_kernel_transform_transpose` as the backward."""
    return kernel_transform(kernel, 4)


def _kernel_transform_f4_fwd(kernel):
    return kernel_transform(kernel, 4), None


def _kernel_transform_f4_bwd(_, ct):
    return (_kernel_transform_transpose(ct, 4),)


_kernel_transform_f4.defvjp(_kernel_transform_f4_fwd, _kernel_transform_f4_bwd)


@jax.custom_vjp
def _f4_transformed(x: jax.Array, transformed: jax.Array) -> jax.Array:
    """F(4x4, 3x3) of ``x`` ``[B, H, W, Cin]`` with a transformed kernel ``[36, Cin, Cout]``."""
    return _winograd_from_transformed(x, transformed, 4)


def _f4_fwd(x, transformed):
    return _winograd_from_transformed(x, transformed, 4), (x, transformed)


def _f4_bwd(residuals, dy):
    x, transformed = residuals
    return _winograd_vjp_transformed(x, transformed, dy, 4)


_f4_transformed.defvjp(_f4_fwd, _f4_bwd)
