"""DDIM sampling against diffusers' DDIMScheduler: timesteps and the deterministic step."""

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

from ssd_jax.configs import ConfigError, SchedulerConfig
from ssd_jax.sampling.ddim import ddim_schedule, ddim_step, ddim_timesteps

BASE = dict(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear")


@pytest.mark.parametrize("spacing,offset", [("leading", 1), ("leading", 0), ("trailing", 0), ("linspace", 0)])
@pytest.mark.parametrize("steps", [1, 3, 10, 50, 333])
def test_timesteps_equal_diffusers(spacing, offset, steps):
    ref = DDIMScheduler(**BASE, timestep_spacing=spacing, steps_offset=offset)
    ref.set_timesteps(steps)
    cfg = SchedulerConfig.from_diffusers(dict(ref.config))
    np.testing.assert_array_equal(ddim_timesteps(cfg, steps), ref.timesteps.numpy())


@pytest.mark.parametrize("ptype", ["v_prediction", "epsilon", "sample"])
@pytest.mark.parametrize("spacing,alpha_one,clip", [("trailing", False, False), ("leading", True, True),
                                                    ("linspace", False, True)])
def test_a_whole_ddim_trajectory_equals_diffusers(ptype, spacing, alpha_one, clip):
    ref = DDIMScheduler(**BASE, prediction_type=ptype, timestep_spacing=spacing, set_alpha_to_one=alpha_one,
                        clip_sample=clip, steps_offset=1)
    steps = 7
    ref.set_timesteps(steps)
    cfg = SchedulerConfig.from_diffusers(dict(ref.config))
    sched = ddim_schedule(cfg, steps)
    g = torch.Generator().manual_seed(0)
    x_ref = torch.randn(1, 4, 5, 6, generator=g)
    x = x_ref.numpy()
    for i, t in enumerate(ref.timesteps):
        out = torch.randn(1, 4, 5, 6, generator=g) * 1.5  # a stand-in for the UNet's output
        step = ref.step(out, t, x_ref)
        x, x0 = ddim_step(cfg, out.numpy(), x, sched.alpha_bar[i], sched.alpha_bar_prev[i])
        np.testing.assert_allclose(np.asarray(x0), step.pred_original_sample.numpy(), rtol=2e-5, atol=2e-5)
        np.testing.assert_allclose(np.asarray(x), step.prev_sample.numpy(), rtol=2e-5, atol=2e-5)
        x_ref = step.prev_sample


def test_sampling_options_are_read_and_checked():
    cfg = SchedulerConfig.from_diffusers({**BASE, "timestep_spacing": "trailing", "steps_offset": 1,
                                          "set_alpha_to_one": False, "clip_sample": False})
    assert (cfg.timestep_spacing, cfg.steps_offset, cfg.set_alpha_to_one, cfg.clip_sample) == ("trailing", 1, False, False)
    assert SchedulerConfig().clip_sample and SchedulerConfig().timestep_spacing == "leading"  # diffusers' defaults
    with pytest.raises(ConfigError, match="timestep_spacing='karras'"):
        SchedulerConfig.from_diffusers({"timestep_spacing": "karras"})
    with pytest.raises(ConfigError, match="steps_offset='1' is not a int"):
        SchedulerConfig.from_diffusers({"steps_offset": "1"})
    with pytest.raises(ConfigError, match=r"sampling steps must be in \[1, 1000\], got 0"):
        ddim_timesteps(cfg, 0)
    with pytest.raises(ConfigError, match="thresholding"):
        ddim_schedule(SchedulerConfig(thresholding=True), 10)
