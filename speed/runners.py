"""What ``speed.timing`` times: one runner per framework and setting, built inside the process that
runs it (see ``speed.workers``).

A runner's ``once()`` runs one call to completion and records its wall time and memory: the device
allocator's peak on GPU, the resident-set growth during the call on CPU. Torch is imported inside
the torch runners only, so that the JAX worker process never loads it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import resource
import statistics
import threading
import time
from types import SimpleNamespace

import jax
import numpy as np

# ------------------------------------------------------------------------------------------ measuring


class PeakRSS:
    """Samples the resident set size in a thread: peak growth over the value at start (bytes)."""

    def __init__(self, interval: float = 0.005):
        self.interval, self.peak, self._stop = interval, 0, threading.Event()

    @staticmethod
    def rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    def __enter__(self):
        self.base = self.rss()
        self.peak = self.base
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, self.rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss())
        self.growth = self.peak - self.base


@dataclasses.dataclass
class Runner:
    """One thing to time: ``call()`` runs it to completion; ``device_peak()`` reads the device
    allocator's peak (GPU)."""

    name: str
    call: object
    times: list = dataclasses.field(default_factory=list)
    memory: list = dataclasses.field(default_factory=list)
    counters: list = dataclasses.field(default_factory=list)
    reset_memory: object = None
    device_peak: object = None
    setup: object = None  # run before each call, untimed (e.g. torch's memory-format switch)

    def once(self, cpu: bool, record: bool = True) -> tuple[float, int | None, dict]:
        """One call: ``(seconds, memory bytes or None, process counters)``, the counters being this
        process's user and system CPU seconds, minor page faults and (CPU) peak resident set during
        the call, and its process id; also appended to ``times`` / ``memory`` / ``counters`` when
        ``record``. ``memory`` is the device allocator's peak on GPU, the resident set's growth
        during the call on CPU (near 0 where freed memory stays in the process, e.g. under glibc
        malloc tunables)."""
        if self.setup:
            self.setup()
        if self.reset_memory:
            self.reset_memory()
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        with PeakRSS() if cpu else contextlib.nullcontext() as m:
            t0 = time.perf_counter()
            self.call()
            dt = time.perf_counter() - t0
        if cpu:
            mem, peak_rss = m.growth, m.peak
        else:
            mem, peak_rss = self.device_peak() if self.device_peak else None, None
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        counters = {"user_s": r1.ru_utime - r0.ru_utime, "system_s": r1.ru_stime - r0.ru_stime,
                    "minor_faults": r1.ru_minflt - r0.ru_minflt, "peak_rss_bytes": peak_rss, "pid": os.getpid()}
        if record:
            self.record(dt, mem, counters)
        return dt, mem, counters

    def record(self, seconds: float, memory: int | None, counters: dict) -> None:
        self.times.append(seconds)
        self.memory.append(memory)
        self.counters.append(counters)

    def stats(self) -> dict:
        t = self.times
        mem = [m for m in self.memory if m is not None]
        per_call = {k: [c[k] for c in self.counters] for k in ("user_s", "system_s", "minor_faults", "peak_rss_bytes", "pid")}
        return {"median_s": statistics.median(t), "mean_s": statistics.fmean(t), "min_s": min(t), "max_s": max(t),
                "n": len(t), "times_s": list(t), **per_call, "peak_memory_bytes": max(mem) if mem else None}


def _square_matmul_peak(make, max_n: int = 4096, min_call_s: float = 0.25) -> float:
    """FLOP/s of an n x n @ n x n matmul, n doubling from 512 until one call takes ``min_call_s``
    (or n reaches ``max_n``), then the best of 3 timings of k calls each, k such that a timing takes
    ``min_call_s`` (k > 1 on a GPU, where one 4096 matmul takes ~1 ms): a practical peak, in bounded
    time even where a dtype falls back to slow kernels (torch's bf16 on a CPU without avx512_bf16:
    ~0.3 GFLOP/s). ``make(n)`` returns a call that runs one matmul to completion."""
    n = 512
    while True:
        call = make(n)
        call()  # compile / first touch
        t0 = time.perf_counter()
        call()
        first = time.perf_counter() - t0
        if first >= min_call_s or n >= max_n:
            break
        n *= 2
    k = max(1, math.ceil(min_call_s / max(first, 1e-9)))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(k):
            call()
        times.append((time.perf_counter() - t0) / k)
    return 2 * n ** 3 / min(times)


def matmul_peak(dtype: str) -> float:
    """FLOP/s of a large jitted matmul: a practical peak of this device for ``dtype``."""
    import jax.numpy as jnp

    f = jax.jit(lambda x: x @ x)

    def make(n):
        a = jnp.ones((n, n), dtype)
        return lambda: f(a).block_until_ready()

    return _square_matmul_peak(make)


def torch_matmul_peak(dtype: str, cuda: bool) -> float:
    """The same for torch's matmul (oneDNN / MKL on CPU, cuBLAS on GPU)."""
    import torch

    device = "cuda" if cuda else "cpu"

    def make(n):
        a = torch.ones((n, n), dtype=getattr(torch, dtype), device=device)

        def call():
            a @ a
            if cuda:
                torch.cuda.synchronize()
        return call

    with torch.inference_mode():
        return _square_matmul_peak(make)


def _flops(compiled) -> float | None:
    """FLOPs of a compiled (or lowered) function by XLA's cost analysis."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float(cost["flops"]) if cost and "flops" in cost else None


def nominal_flops(direct_fn, *args) -> float | None:
    """The model's FLOPs with direct convolutions (Winograd executes fewer multiplications; the
    achieved FLOP/s is quoted against this nominal count, as for torch), from the unoptimised HLO
    of ``direct_fn``: the same function built with ``conv_algorithm="direct"``."""
    return _flops(jax.jit(direct_fn).lower(*args))


def _jax_memory(compiled) -> int | None:
    """Arguments + outputs + temporaries by XLA's buffer assignment, an output that reuses a donated
    argument's buffer counted once."""
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.output_size_in_bytes + m.argument_size_in_bytes - m.alias_size_in_bytes)
    except (AttributeError, NotImplementedError, TypeError):
        return None


# ------------------------------------------------------------------------------------------ models


def model_configs(unet: str) -> tuple[dict, dict]:
    """diffusers configs (VAE, UNet): ``full`` SD2 VAE + Marigold UNet, ``half`` with the UNet at
    half width, ``tiny`` the test configs (a smoke run of the harness, not a benchmark)."""
    from convert import reference_configs as rc

    if unet == "tiny":
        return rc.TINY_VAE, rc.TINY_UNET
    return rc.SD2_VAE, (rc.MARIGOLD_UNET if unet == "full" else rc.half_width_unet(rc.MARIGOLD_UNET))


def forward_inputs(b: int, h: int, w: int, seed: int = 0, density: float = 0.01):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32)
    valid = rng.uniform(size=(b, h, w)) < density
    sparse = np.where(valid, rng.uniform(0.5, 20, (b, h, w)), 0).astype(np.float32)
    return rgb, sparse, valid


def compile_timed(jitted, direct_fn, *args) -> tuple[object, dict]:
    """Lower and compile ``jitted(*args)``, timing each phase apart, with XLA's FLOPs and memory
    (``direct_fn``: the un-jitted function with direct convolutions, for the nominal FLOP count;
    None: no count)."""
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, {"trace_lower_s": t1 - t0, "compile_s": t2 - t1, "executed_flops": _flops(compiled),
                      "flops": nominal_flops(direct_fn, *args) if direct_fn else None, "xla_memory_bytes": _jax_memory(compiled)}


def jax_device_peak():
    """A reader of the device allocator's peak (None on CPU, where the resident set is sampled)."""
    dev = jax.devices()[0]
    return (lambda: dev.memory_stats().get("peak_bytes_in_use")) if dev.platform != "cpu" else None


def jax_forward(params, config, dtype: str, b: int, h: int, w: int) -> tuple[Runner, dict]:
    import jax.numpy as jnp

    from ssd_jax.model import SSDModel

    model, direct = SSDModel(config, dtype), SSDModel(config, dtype, conv_algorithm="direct")
    rgb, sparse, valid = (jnp.asarray(x) for x in forward_inputs(b, h, w))
    compiled, info = compile_timed(jax.jit(model.predict), direct.predict, params, rgb, sparse, valid, sparse, valid)
    return Runner(f"jax {dtype}", lambda: jax.block_until_ready(compiled(params, rgb, sparse, valid, sparse, valid)),
                  device_peak=jax_device_peak()), info


def torch_forward(ref, dtype: str, b: int, h: int, w: int, layout: str) -> Runner:
    import torch

    device = next(ref.parameters()).device
    rgb, sparse, _ = forward_inputs(b, h, w)
    rgb_t = torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))).to(device)
    if layout == "channels_last":
        rgb_t = rgb_t.contiguous(memory_format=torch.channels_last)
    sparse_t = torch.from_numpy(sparse).to(device)
    cuda = device.type == "cuda"

    def setup():
        ref.to(memory_format=torch.channels_last if layout == "channels_last" else torch.contiguous_format)

    def call():
        with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, enabled=dtype == "bfloat16"):
            out = ref(rgb_t, sparse_t)
        if cuda:
            torch.cuda.synchronize()
        return out

    def reset():
        if cuda:
            torch.cuda.reset_peak_memory_stats()

    return Runner(f"torch {dtype} {layout}", call, reset_memory=reset,
                  device_peak=(torch.cuda.max_memory_allocated if cuda else None), setup=setup)


# ------------------------------------------------------------------------------------------ Marigold-DC


def dc_scheduler():
    """Marigold-E2E's scheduler config (Marigold-DC samples it at trailing spacing) for both sides."""
    from convert import reference_configs as rc
    from ssd_jax.configs import SchedulerConfig

    return SchedulerConfig.from_diffusers(rc.MARIGOLD_SCHEDULER)


def dc_inputs(h: int, w: int, latent_hw: tuple[int, int], seed: int = 0):
    """One image's forward inputs and its x_T ``[1, 1, *latent_hw, 4]`` (one ensemble member;
    ``latent_hw`` from ``ssd_jax.marigold.latent_size``)."""
    rgb, sparse, valid = forward_inputs(1, h, w, seed)
    noise = np.random.default_rng(seed + 1).standard_normal((1, 1, *latent_hw, 4)).astype(np.float32)
    return rgb, sparse, valid, noise


def jax_marigold_dc(params, config, dtype: str, h: int, w: int, steps: int) -> tuple[Runner, dict]:
    """Marigold-DC for ``steps`` guided steps on one image, one member: the whole loop jitted, with
    D's activations kept for its backward where they fit in free memory, else recomputed, as
    ``ssd_jax.pipeline`` runs it (``info["d_remat"]``)."""
    import jax.numpy as jnp

    from ssd_jax import marigold
    from ssd_jax.methods.marigold_dc import MarigoldDC
    from ssd_jax.model import SSDModel
    from ssd_jax.runtime.memory import shortfall

    model = SSDModel(dataclasses.replace(config, scheduler=dc_scheduler()), dtype)
    schedule = marigold.schedule_for(model, steps, MarigoldDC.timestep_spacing)
    rgb, sparse, valid, noise = (jnp.asarray(x) for x in dc_inputs(h, w, marigold.latent_size(model, (h, w))))
    for remat in (False, True):
        fn = jax.jit(lambda p, r, n, s, v, remat=remat: marigold.predict_dc(model, p, r, n, s, v, schedule, remat=remat))
        compiled, info = compile_timed(fn, None, params, rgb, noise, sparse, valid)
        if shortfall(compiled, jax.devices()[0]) is None:
            break
    info["d_remat"] = remat
    return Runner(f"jax marigold-dc {dtype}", lambda: jax.block_until_ready(compiled(params, rgb, noise, sparse, valid)),
                  device_peak=jax_device_peak()), info


def torch_marigold_dc(ref, dtype: str, h: int, w: int, layout: str, steps: int) -> Runner:
    """The torch reference Marigold-DC (``convert.torch_marigold``) on the weights of ``ref``, a
    ``TorchSSD`` (its D_C's D as the plain decoder, as in JAX)."""
    import torch

    from convert.torch_marigold import marigold_of

    device = next(ref.parameters()).device
    dc = marigold_of(ref, dc_scheduler(), "marigold-dc").to(device)
    f = 2 ** (len(ref.vae.config.block_out_channels) - 1)  # as ssd_jax.marigold.latent_size, from torch's config
    rgb, sparse, _, noise = dc_inputs(h, w, (h // f, w // f))
    rgb_t = torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))).to(device)
    noise_t = torch.from_numpy(np.ascontiguousarray(noise[0].transpose(0, 3, 1, 2))).to(device)
    if layout == "channels_last":
        rgb_t, noise_t = (x.contiguous(memory_format=torch.channels_last) for x in (rgb_t, noise_t))
    sparse_t = torch.from_numpy(sparse[0]).to(device)
    cuda = device.type == "cuda"

    def setup():
        dc.to(memory_format=torch.channels_last if layout == "channels_last" else torch.contiguous_format)

    def call():
        with torch.autocast(device.type, torch.bfloat16, enabled=dtype == "bfloat16"):
            out = dc(rgb_t, sparse_t, noise_t, steps)
        if cuda:
            torch.cuda.synchronize()
        return out

    return Runner(f"torch marigold-dc {dtype} {layout}", call,
                  reset_memory=(torch.cuda.reset_peak_memory_stats if cuda else None),
                  device_peak=(torch.cuda.max_memory_allocated if cuda else None), setup=setup)


# ------------------------------------------------------------------------------------------ training


PAPER_OPTIM = SimpleNamespace(steps=20000, warmup_steps=100, final_lr_ratio=0.01, lr_decoder=3e-5, lr_unet=3e-6,
                              lr_unet_alone=3e-5, adam_b1=0.9, adam_b2=0.999, adam_eps=1e-8, weight_decay=1e-2,
                              grad_clip=1.0, grad_clip_fused=True, accumulation=1,
                              variant="late_fusion")  # the fused clip: the full model fits 24 GB


def train_batch(b: int, h: int, w: int, seed: int = 0, interpolated: bool = False) -> dict:
    """A random batch; ``interpolated``: with the pre-completed condition (``frozen_vae_interpolated``)."""
    rng = np.random.default_rng(seed)
    valid = rng.uniform(size=(b, h, w)) < 0.95
    batch = {"rgb": rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32),
             "depth": np.where(valid, rng.uniform(0.5, 10, (b, h, w)), 0).astype(np.float32),
             "valid": valid, "sparse": valid & (rng.uniform(size=(b, h, w)) < 0.02)}
    if interpolated:
        from ssd_jax.depth.interpolation import interpolate_batch

        batch["interpolated"] = interpolate_batch(np.where(batch["sparse"], batch["depth"], 0), batch["sparse"])
    return batch


def jax_train(params, config, dtype: str, remat: bool, batch: dict, keep_params: bool = True) -> tuple[Runner, dict]:
    """The runner of one optimizer step of the paper's recipe for ``config.variant``. The step
    donates its trainable params: ``keep_params`` copies them first (the caller's ``params`` stay
    usable, e.g. for a forward runner)."""
    import jax.numpy as jnp

    from ssd_jax.model import SSDModel
    from ssd_jax.params import split_params
    from ssd_jax.training.optim import make_optimizer
    from ssd_jax.training.step import make_train_step

    model = SSDModel(config, dtype, remat)
    tx = make_optimizer(SimpleNamespace(**{**vars(PAPER_OPTIM), "variant": config.variant}))
    trainable, frozen = split_params(params, config.variant)
    if keep_params:
        trainable = jax.tree_util.tree_map(jnp.copy, trainable)
    state = {"trainable": trainable, "opt": tx.init(trainable)}
    jb = {k: jnp.asarray(v) for k, v in batch.items()}
    step = make_train_step(model, tx)
    direct_step = make_train_step(SSDModel(config, dtype, remat, conv_algorithm="direct"), tx)
    compiled, info = compile_timed(jax.jit(step, donate_argnums=(0, 1)), direct_step, state["trainable"], state["opt"],
                                   frozen, jb)

    def call():
        state["trainable"], state["opt"], m = compiled(state["trainable"], state["opt"], frozen, jb)
        jax.block_until_ready(m)

    return Runner(f"jax train {dtype}{' remat' if remat else ''}", call, device_peak=jax_device_peak()), info


def torch_train(ref, dtype: str, remat: bool, batch: dict, layout: str) -> Runner:
    import torch

    from convert.torch_training import torch_optimizer, torch_train_step

    device = next(ref.parameters()).device
    ref.train()
    if remat:
        ref.unet.enable_gradient_checkpointing()
    opt = torch_optimizer(ref)
    cuda = device.type == "cuda"

    def setup():
        ref.to(memory_format=torch.channels_last if layout == "channels_last" else torch.contiguous_format)

    def call():
        with torch.autocast(device.type, torch.bfloat16, enabled=dtype == "bfloat16"):
            torch_train_step(ref, opt, batch)
        if cuda:
            torch.cuda.synchronize()

    return Runner(f"torch train {dtype} {layout}", call,
                  reset_memory=(torch.cuda.reset_peak_memory_stats if cuda else None),
                  device_peak=(torch.cuda.max_memory_allocated if cuda else None), setup=setup)
