"""Least-squares aligner and depth normalisation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from ssd_jax.depth.align import align, fit_scale_shift
from ssd_jax.depth.normalize import normalize_depth, percentile_range

rng = np.random.default_rng(0)


def lstsq_numpy(p, t, m):
    a = np.stack([p[m], np.ones(m.sum())], 1).astype(np.float64)
    return np.linalg.lstsq(a, t[m].astype(np.float64), rcond=None)[0]


def lstsq_torch(p, t, m):
    a = torch.from_numpy(np.stack([p[m], np.ones(m.sum())], 1).astype(np.float64))
    return torch.linalg.lstsq(a, torch.from_numpy(t[m].astype(np.float64))[:, None]).solution[:, 0].numpy()


def batch(kind, b=5, shape=(17, 23)):
    rng = np.random.default_rng(["random", "offset", "narrow"].index(kind))  # the same data in any test order
    p = rng.uniform(-1, 1, (b,) + shape).astype(np.float32)
    if kind == "offset":  # ill-conditioned for the normal equations: tiny spread on a big offset
        p = (100.0 + 1e-3 * p).astype(np.float32)
    if kind == "narrow":
        p = (1e-3 * p).astype(np.float32)
    scale = rng.uniform(0.5, 20, b)
    shift = rng.uniform(-5, 5, b)
    t = (scale[:, None, None] * p + shift[:, None, None] + rng.normal(0, 0.1, p.shape)).astype(np.float32)
    m = rng.uniform(size=p.shape) < rng.uniform(0.01, 0.5, (b, 1, 1))
    m[:, 0, :2] = True
    return p, t, m


@pytest.mark.parametrize("kind", ["random", "offset", "narrow"])
def test_matches_numpy_and_torch_lstsq(kind):
    p, t, m = batch(kind)
    scale, shift, deg = jax.jit(fit_scale_shift)(jnp.asarray(p), jnp.asarray(t), jnp.asarray(m))
    assert not np.any(np.asarray(deg))
    for i in range(p.shape[0]):
        ref_np, ref_t = lstsq_numpy(p[i], t[i], m[i]), lstsq_torch(p[i], t[i], m[i])
        # Compare the fitted values (what is used), relative to the target's scale: on the offset
        # batch scale and shift are ill-conditioned, and the two float64 references differ in them
        # by ~1e-9 relative while their fitted values agree.
        fit_ref = ref_np[0] * p[i].astype(np.float64) + ref_np[1]
        fit_t = ref_t[0] * p[i].astype(np.float64) + ref_t[1]
        assert np.abs(fit_ref - fit_t).max() / np.abs(t[i]).max() < 1e-9, (kind, i)
        fit = float(scale[i]) * p[i].astype(np.float64) + float(shift[i])
        tol = 1e-5 if kind == "random" else 2e-3
        assert np.abs(fit - fit_ref).max() / np.abs(t[i]).max() < tol, (kind, i)
    if kind == "random":
        np.testing.assert_allclose(np.asarray(scale), [lstsq_numpy(p[i], t[i], m[i])[0] for i in range(5)], rtol=1e-4)


def test_degenerate_cases_are_flagged_not_nan():
    p = np.stack([rng.uniform(-1, 1, (4, 4)), np.full((4, 4), 0.3), rng.uniform(-1, 1, (4, 4)),
                  rng.uniform(-1, 1, (4, 4))]).astype(np.float32)
    t = rng.uniform(1, 5, (4, 4, 4)).astype(np.float32)
    m = np.zeros((4, 4, 4), bool)
    m[1] = True  # constant prediction over all points
    m[2, 0, 0] = True  # one point
    m[3] = True  # well posed
    t[0] = np.nan  # NaN target where nothing is valid must not leak
    scale, shift, deg = (np.asarray(a) for a in fit_scale_shift(jnp.asarray(p), jnp.asarray(t), jnp.asarray(m)))
    assert deg.tolist() == [True, True, True, False]
    assert np.all(np.isfinite(scale)) and np.all(np.isfinite(shift))
    assert (scale[0], shift[0]) == (1.0, 0.0)
    assert scale[1] == 0 and np.isclose(shift[1], t[1].mean(), rtol=1e-6)
    assert scale[2] == 0 and np.isclose(shift[2], t[2, 0, 0])
    out, _ = align(jnp.asarray(p), jnp.asarray(t), jnp.asarray(m))
    assert np.all(np.isfinite(np.asarray(out)))


def test_normalisation_maps_percentiles_to_minus_one_and_one():
    d = rng.uniform(0.5, 30, (3, 20, 20)).astype(np.float32)
    valid = rng.uniform(size=d.shape) < 0.3
    norm, lo, hi = (np.asarray(a) for a in normalize_depth(jnp.asarray(d), jnp.asarray(valid)))
    for i in range(3):
        ref_lo, ref_hi = np.percentile(d[i][valid[i]], [2, 98])
        tq = torch.quantile(torch.from_numpy(d[i][valid[i]]), torch.tensor([0.02, 0.98])).numpy()
        np.testing.assert_allclose([lo[i], hi[i]], [ref_lo, ref_hi], rtol=1e-5)
        np.testing.assert_allclose([lo[i], hi[i]], tq, rtol=1e-5)
        expect = np.clip(2 * (d[i] - ref_lo) / (ref_hi - ref_lo) - 1, -1, 1)
        np.testing.assert_allclose(norm[i][valid[i]], expect[valid[i]], atol=1e-5)
    assert np.all(norm[~valid] == 0) and norm.min() == -1 and norm.max() == 1


def test_normalisation_with_separate_reference_and_empty_reference():
    d = np.linspace(1, 10, 100, dtype=np.float32).reshape(1, 10, 10)
    ref = np.zeros_like(d, bool)
    ref[0, :5] = True  # depths 1..5.5
    norm, lo, hi = normalize_depth(jnp.asarray(d), jnp.ones_like(jnp.asarray(ref)), jnp.asarray(ref))
    assert float(hi[0]) < 6 and float(np.asarray(norm)[0, -1, -1]) == 1.0  # far pixels clip
    norm, lo, hi = normalize_depth(jnp.asarray(d), jnp.zeros_like(jnp.asarray(ref)))
    assert np.all(np.asarray(norm) == 0) and np.isfinite(float(lo[0])) and np.isfinite(float(hi[0]))
    # One unique depth: no division by zero.
    lo, hi = percentile_range(jnp.full((1, 4, 4), 3.0), jnp.ones((1, 4, 4), bool))
    n, _, _ = normalize_depth(jnp.full((1, 4, 4), 3.0), jnp.ones((1, 4, 4), bool))
    assert np.all(np.isfinite(np.asarray(n)))
