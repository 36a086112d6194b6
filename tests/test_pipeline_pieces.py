"""Processing grid, sparse-point transfer, scheduler constants."""

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

from ssd_jax.configs import ConfigError, SchedulerConfig
from ssd_jax.model import predicted_x0
from ssd_jax.pipeline import padded, processing_size, resize_and_pad, sparse_to_grid


def test_processing_size_as_marigold():
    assert processing_size(480, 640, 768) == (576, 768)
    assert processing_size(1216, 1936, 768) == (482, 768)  # DDAD
    assert (padded(482), padded(768)) == (488, 768)
    assert processing_size(228, 304, 0) == (228, 304)
    assert processing_size(352, 1216, 768) == (222, 768)


def test_sparse_points_move_without_blending():
    sp = np.zeros((10, 10), np.float32)
    sp[0, 0], sp[0, 1], sp[9, 9] = 5.0, 3.0, 7.0  # the first two land in one cell of a 5x5 grid
    grid, valid = sparse_to_grid(sp, sp > 0, (5, 5), (8, 8))
    assert valid.sum() == 2 and grid[0, 0] == 3.0 and grid[4, 4] == 7.0
    assert set(np.unique(grid[valid])) <= {3.0, 7.0}  # values are moved, never averaged
    assert not valid[5:].any() and not valid[:, 5:].any()  # padding holds no points


def test_resize_and_pad_replicates_edges():
    import jax.numpy as jnp

    x = np.arange(2 * 5 * 6 * 3, dtype=np.float32).reshape(1, 5 * 2, 6, 3)
    out = np.asarray(resize_and_pad(jnp.asarray(x), (10, 6), (16, 8)))
    np.testing.assert_array_equal(out[:, :10, :6], x)
    np.testing.assert_array_equal(out[:, 12, 7], x[:, 9, 5])


def test_alpha_bar_matches_diffusers():
    raw = dict(DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                             prediction_type="v_prediction").config)
    cfg = SchedulerConfig.from_diffusers(raw)
    ref = DDIMScheduler.from_config(raw).alphas_cumprod.numpy()
    np.testing.assert_allclose(cfg.alphas_cumprod(), ref, rtol=1e-5)
    assert abs(cfg.alpha_bar(999) - 0.004660) < 1e-5


@pytest.mark.parametrize("ptype", ["v_prediction", "epsilon"])
def test_x0_formula_matches_diffusers_step_output(ptype):
    s = DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, prediction_type=ptype,
                      clip_sample=False)
    s.set_timesteps(1)
    x_t, out = torch.randn(1, 4, 3, 3), torch.randn(1, 4, 3, 3)
    ref = s.step(out, 999, x_t).pred_original_sample
    cfg = SchedulerConfig(prediction_type=ptype)
    got = predicted_x0(out.numpy(), x_t.numpy(), cfg.alpha_bar(999), ptype)
    np.testing.assert_allclose(got, ref.numpy(), rtol=1e-4, atol=1e-4)


def test_scheduler_refusals():
    with pytest.raises(ConfigError, match="prediction_type"):
        SchedulerConfig(prediction_type="flow")
    with pytest.raises(ConfigError, match="beta_schedule"):
        SchedulerConfig(beta_schedule="squaredcos_cap_v2")
    with pytest.raises(ConfigError, match="rescale_betas_zero_snr"):
        SchedulerConfig.from_diffusers({"rescale_betas_zero_snr": True})
