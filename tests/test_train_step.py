"""One training step in JAX equals the same step in torch, and the LR schedule is Marigold's."""


import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import torch

from convert import reference_configs as rc
from convert.torch_conditional_decoder import TorchConditionalDecoder
from convert.torch_models import (
    build_diffusers_model,
    randomize_vectors_,
    state_dict_numpy,
)
from convert.torch_pipeline import TorchSSD
from convert.torch_training import torch_loss
from convert.weights import flax_to_torch, torch_to_flax
from ssd_jax.configs import SSDConfig, config_from_dict
from ssd_jax.model import SSDModel
from ssd_jax.models.build import param_shapes
from ssd_jax.models.conditional_decoder import conditional_decoder_shapes
from ssd_jax.params import inference_params, split_params
from ssd_jax.training.optim import clip_by_global_norm, iter_exponential, make_optimizer
from ssd_jax.training.step import make_train_step
from train.config import TrainConfig

pytestmark = pytest.mark.parity


class IterExponential:
    """Marigold's schedule (src/util/lr_scheduler.py), re-derived from its definition."""

    def __init__(self, total_iter_length, final_ratio, warmup_steps=0):
        self.total_length = total_iter_length
        self.effective_length = total_iter_length - warmup_steps
        self.final_ratio = final_ratio
        self.warmup_steps = warmup_steps

    def __call__(self, n_iter):
        if self.warmup_steps > 0 and n_iter < self.warmup_steps:
            return 1.0 * n_iter / self.warmup_steps
        if n_iter >= self.total_length:
            return self.final_ratio
        actual = n_iter - self.warmup_steps
        return float(np.exp(actual / self.effective_length * np.log(self.final_ratio)))


@pytest.mark.parametrize("total,warmup", [(20000, 100), (50, 5), (30, 0)])
def test_schedule_matches_iter_exponential(total, warmup):
    ref = IterExponential(total, 0.01, warmup)
    ours = jax.jit(iter_exponential(3e-5, total, 0.01, warmup))
    steps = sorted(set(list(range(min(total, 300))) + list(range(0, total + 5, max(1, total // 200)))
                       + [total - 1, total, total + 3]))
    got = np.asarray(jax.vmap(ours)(jnp.asarray(steps)))
    want = 3e-5 * np.array([ref(s) for s in steps])
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-14)


def _batches(n, b, h, w, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        depth = rng.uniform(0.5, 10, (b, h, w)).astype(np.float32)
        valid = rng.uniform(size=(b, h, w)) < 0.9
        sparse = valid & (rng.uniform(size=(b, h, w)) < 0.05)
        out.append({"rgb": rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32), "depth": np.where(valid, depth, 0),
                    "valid": valid, "sparse": sparse})
    return out


@pytest.mark.parametrize("max_norm", [0.5, 100.0])
def test_clip_by_global_norm_matches_torch(max_norm):
    rng = np.random.default_rng(5)
    grads = {"a": rng.standard_normal((3, 4)).astype(np.float32), "b": {"c": rng.standard_normal(7).astype(np.float32)}}
    clipped, _ = clip_by_global_norm(max_norm).update(jax.tree_util.tree_map(jnp.asarray, grads), optax.EmptyState())
    tensors = [torch.nn.Parameter(torch.zeros(g.shape)) for g in (grads["a"], grads["b"]["c"])]
    for t, g in zip(tensors, (grads["a"], grads["b"]["c"]), strict=True):
        t.grad = torch.from_numpy(g.copy())
    torch.nn.utils.clip_grad_norm_(tensors, max_norm)
    np.testing.assert_allclose(clipped["a"], tensors[0].grad.numpy(), rtol=1e-6)
    np.testing.assert_allclose(clipped["b"]["c"], tensors[1].grad.numpy(), rtol=1e-6)
    if max_norm > 10:
        np.testing.assert_array_equal(clipped["a"], grads["a"])  # under the threshold: untouched


def test_clipped_gradients_are_not_written_to_memory():
    """The clip's factor fuses into the AdamW moment updates: with params and state donated, the
    update needs no temporaries the size of the gradients (optax.clip_by_global_norm: one per leaf)."""
    params = {f"w{i}": jnp.ones((256, 256)) for i in range(4)}
    leaf_bytes = 256 * 256 * 4

    def temp_bytes(tx, params):
        """XLA's temporaries of one donated update by ``tx`` (the params as their own gradients)."""
        def step(p, o, g):
            u, o = tx.update(g, o, p)
            return optax.apply_updates(p, u), o

        compiled = jax.jit(step, donate_argnums=(0, 1)).lower(params, tx.init(params), params).compile()
        return compiled.memory_analysis().temp_size_in_bytes

    assert temp_bytes(optax.chain(clip_by_global_norm(1.0), optax.adamw(1e-3)), params) < leaf_bytes
    # what the test guards against
    assert temp_bytes(optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-3)), params) >= 4 * leaf_bytes
    # make_optimizer takes it with grad_clip_fused (the default keeps optax's)
    groups = {"unet": params, "conditional_decoder": {"w": jnp.ones((256, 256))}}
    for fused, small in ((True, True), (False, False)):
        tx = make_optimizer(TrainConfig(grad_clip_fused=fused, accumulation=1))
        assert (temp_bytes(tx, groups) < leaf_bytes) == small, fused


def test_optimizer_step_matches_torch_adamw():
    """2 optimizer steps (warm-up 1: the first has lr 0 and only moves the moments), accumulation
    2, the paper's two lr groups (3e-5 D_C, 3e-6 UNet), active grad clipping, frozen E."""
    cfg = TrainConfig(steps=10, warmup_steps=1, accumulation=2, lr_decoder=3e-5, lr_unet=3e-6, grad_clip=0.5,
                      final_lr_ratio=0.01)
    vae_t = build_diffusers_model(rc.TINY_VAE, seed=21)
    unet_t = build_diffusers_model(rc.TINY_UNET, seed=22)
    torch.manual_seed(23)
    dc_t = TorchConditionalDecoder(rc.TINY_VAE)
    randomize_vectors_(dc_t, 23)
    with torch.no_grad():
        for f in dc_t.fusion:
            f.weight.normal_(0, 0.05)
    emb = np.random.default_rng(0).standard_normal((77, 32)).astype(np.float32)
    vae_cfg, unet_cfg = config_from_dict(rc.TINY_VAE), config_from_dict(rc.TINY_UNET)
    ssd_cfg = SSDConfig(vae_cfg, unet_cfg)
    vae_p = torch_to_flax(state_dict_numpy(vae_t), param_shapes(vae_cfg))
    trainable, frozen = split_params(inference_params(
        vae_p, torch_to_flax(state_dict_numpy(unet_t), param_shapes(unet_cfg)),
        torch_to_flax(state_dict_numpy(dc_t), conditional_decoder_shapes(vae_cfg)), emb))
    start = jax.tree_util.tree_map(np.array, trainable)

    ref = TorchSSD(vae_t, unet_t, dc_t, torch.from_numpy(emb), ssd_cfg.scheduler.alpha_bar(999)).train()
    for p in vae_t.parameters():
        p.requires_grad_(False)
    named = {"conditional_decoder": dict(dc_t.named_parameters()), "unet": dict(unet_t.named_parameters())}
    opt = torch.optim.AdamW([{"params": list(named["conditional_decoder"].values()), "lr": cfg.lr_decoder},
                             {"params": list(named["unet"].values()), "lr": cfg.lr_unet}],
                            betas=(cfg.adam_b1, cfg.adam_b2), eps=cfg.adam_eps, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, IterExponential(cfg.steps, cfg.final_lr_ratio, cfg.warmup_steps))
    batches = _batches(4, 2, 16, 24)
    norms, grad_mag = [], {}
    for k in range(2):
        for batch in batches[2 * k: 2 * k + 2]:
            (torch_loss(ref, batch) / cfg.accumulation).backward()
        for g, params in named.items():
            for n, p in params.items():
                a = p.grad.abs().numpy()
                grad_mag[(g, n)] = np.maximum(grad_mag.get((g, n), 0.0), a)
        norms.append(float(torch.nn.utils.clip_grad_norm_([p for p in ref.parameters() if p.requires_grad], cfg.grad_clip)))
        opt.step()
        sched.step()
        opt.zero_grad()
    assert min(norms) > cfg.grad_clip  # clipping was exercised

    model = SSDModel(ssd_cfg)
    tx = make_optimizer(cfg)
    step = jax.jit(make_train_step(model, tx))
    opt_state = tx.init(trainable)
    for batch in batches:
        trainable, opt_state, m = step(trainable, opt_state, frozen, {k: jnp.asarray(v) for k, v in batch.items()})

    # Adam divides by |g| + eps: where a gradient is ~0 (a bias right before a GroupNorm has an
    # exactly-zero gradient) the float noise of either framework becomes an update of up to ~lr in
    # a random direction. Elements whose gradient is below 1e-6 of the largest are checked for
    # |update| <= lr;
    # all others must give the same updated params.
    top = max(float(m_.max()) for m_ in grad_mag.values())
    diff_max, p_max, upd_err, n_noise, n_all = 0.0, 0.0, 0.0, 0, 0
    for group, lr in (("unet", cfg.lr_unet), ("conditional_decoder", cfg.lr_decoder)):
        got, before = flax_to_torch(trainable[group]), flax_to_torch(start[group])
        for key, p in named[group].items():
            want = p.detach().numpy()
            d_ref, d_got = want - before[key], got[key] - before[key]
            assert np.abs(d_ref).max() > 0, key  # every trainable tensor moved
            noise = grad_mag[(group, key)] < 1e-6 * top
            n_noise += int(noise.sum())
            n_all += noise.size
            assert np.all(np.abs(d_got[noise]) <= 1.1 * lr), key
            ok = ~noise
            if ok.any():
                diff_max = max(diff_max, float(np.abs(got[key] - want)[ok].max()))
                upd_err = max(upd_err, float(np.abs(d_got - d_ref)[ok].max()) / lr)
            p_max = max(p_max, float(np.abs(want).max()))
    rel = diff_max / p_max
    print(f"step parity: updated params max|jax - torch| / max|torch| = {rel:.2e}; worst update error "
          f"{upd_err:.2e} x lr; {n_noise}/{n_all} zero-gradient elements checked for |update| <= lr")
    assert n_noise < 0.25 * n_all
    assert rel <= 1e-5
    assert upd_err <= 0.1
    # E is frozen: the optimizer holds mu, nu and MultiSteps' accumulator for the trainables only.
    leaves_opt = sum(np.size(x) for x in jax.tree_util.tree_leaves(opt_state))
    n_train = sum(np.size(x) for x in jax.tree_util.tree_leaves(trainable))
    assert 3 * n_train <= leaves_opt <= 3 * n_train + 64
