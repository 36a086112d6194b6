"""im2col convolutions equal lax.conv (values and gradients); which convs ``auto`` sends there."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from ssd_jax.models.layers import conv
from ssd_jax.ops import conv_dispatch
from ssd_jax.ops.im2col import im2col_conv

pytestmark = pytest.mark.core


def rel(a, b):
    return float(jnp.abs(a - b).max() / jnp.abs(b).max())


@pytest.mark.parametrize("shape,kernel,strides,pads", [
    ((2, 5, 7, 16), (3, 3, 16, 24), (1, 1), [(1, 1), (1, 1)]),
    ((1, 9, 8, 8), (3, 3, 8, 8), (2, 2), [(0, 1), (0, 1)]),  # the VAE / UNet downsampler's padding
    ((1, 4, 4, 3), (3, 3, 3, 5), (1, 1), [(0, 0), (0, 0)]),
    ((1, 6, 5, 4), (3, 1, 4, 6), (1, 2), [(1, 1), (0, 0)]),
])
def test_im2col_equals_lax_conv_with_gradients(shape, kernel, strides, pads):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
    k = jnp.asarray(rng.standard_normal(kernel), jnp.float32)

    def ref(x, k):
        return lax.conv_general_dilated(x, k, strides, pads, dimension_numbers=("NHWC", "HWIO", "NHWC"))

    want, got = ref(x, k), im2col_conv(x, k, strides, pads)
    assert got.shape == want.shape and rel(got, want) < 1e-6
    w = jnp.asarray(rng.standard_normal(want.shape), jnp.float32)
    for argnum in (0, 1):
        g_want = jax.grad(lambda *a: jnp.sum(ref(*a) * w), argnum)(x, k)
        g_got = jax.grad(lambda *a: jnp.sum(im2col_conv(*a, strides, pads) * w), argnum)(x, k)
        assert rel(g_got, g_want) < 1e-6, argnum


def test_a_kernel_larger_than_the_input_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        im2col_conv(jnp.zeros((1, 2, 2, 4)), jnp.zeros((3, 3, 4, 4)), (1, 1), [(0, 0), (0, 0)])


def test_auto_on_cpu_sends_small_maps_to_im2col():
    """Under ``auto`` on CPU: 3x3 convs (stride 1 or 2) on maps of <= 32x32 px with >= 256 channels
    become one matmul, larger maps and fewer channels keep lax.conv; ``direct`` and the forced Winograd algorithms
    never take im2col (they convolve what Winograd does not take with lax.conv)."""
    def ops(layer, x, alg):
        params = layer.init(jax.random.PRNGKey(0), x)
        built = layer.clone(conv_general_dilated_cls=conv_dispatch.dispatch_class(alg))
        jaxpr = str(jax.make_jaxpr(lambda p: built.apply(p, x))(params))
        return ("dot_general" in jaxpr, "conv_general_dilated" in jaxpr)

    small, strided_small = jnp.zeros((1, 16, 16, 320)), jnp.zeros((1, 32, 32, 256))
    downsampler = conv(256, 3, stride=2, padding=((0, 1), (0, 1)))
    assert ops(conv(320, 3), small, "auto") == (True, False)
    assert ops(downsampler, strided_small, "auto") == (True, False)
    assert ops(conv(8, 3), jnp.zeros((1, 48, 40, 3)), "auto") == (False, True)  # 1920 px, 3 channels
    assert ops(conv(64, 3), jnp.zeros((1, 16, 16, 128)), "auto") == (False, True)  # 128 channels
    assert ops(conv(320, 3), small, "direct") == (False, True)
    for alg in ("direct", "winograd2", "winograd4"):  # stride 2: not Winograd, and im2col is auto's only
        assert ops(downsampler, strided_small, alg) == (False, True), alg
    assert (conv_dispatch.SMALL_MAP_PIXELS, conv_dispatch.SMALL_MAP_MIN_CHANNELS) == (32 * 32, 256)
