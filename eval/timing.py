"""Runtime benchmark: the JAX pipeline against the torch reference, interleaved in one process.

    python -m eval.timing                                   # CPU defaults: 256x256 and 640x480, fp32
    python -m eval.timing --sizes 640x480,1216x352,768x480 --dtypes float32,bfloat16 --batch-sizes 1,2,4
    python -m eval.timing --train [--train-size 256x256] [--train-unet full|half] [--remat]
    python -m eval.timing --second-process                  # compile time, cold vs persistent cache

Both sides hold the same random weights of the full SD2 VAE + Marigold UNet + D_C (no download).
A measured call is the whole single step on one batch at the processing resolution: E, the UNet,
D_C, the channel mean and the least-squares fit (JAX: one jitted function; torch:
``convert.torch_pipeline.TorchSSD`` under ``inference_mode``, NCHW and channels_last). Calls are
interleaved (JAX, torch, torch-CL, JAX, ...) after warm-up so that machine drift cancels; the
table gives the median and spread (min-max) per setting and the JAX/torch ratio against torch's
faster layout. JAX compile time is reported apart. FLOPs come from XLA's cost analysis of the
compiled function; achieved FLOP/s = FLOPs / median latency, next to a measured matmul peak.
Peak memory: device allocator peaks on GPU; on CPU the resident-set growth during the call.
``--train`` times one optimizer step (forward + backward + AdamW update, accumulation 1) the same
way. Results go to stdout and ``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np


def _sizes(text: str) -> list[tuple[int, int]]:
    """'640x480,256x256' (W x H, as the paper writes resolutions) -> [(H, W), ...]."""
    out = []
    for item in text.split(","):
        w, h = (int(v) for v in item.lower().split("x"))
        if h % 8 or w % 8:
            raise SystemExit(f"error: size {item} must be a multiple of 8 on both sides (the processing grid)")
        out.append((h, w))
    return out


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
    """One thing to time: ``call()`` runs it to completion; ``peak_memory()`` reads device peaks."""

    name: str
    call: object
    times: list = dataclasses.field(default_factory=list)
    memory: list = dataclasses.field(default_factory=list)
    reset_memory: object = None
    device_peak: object = None
    setup: object = None  # run before each call, untimed (e.g. torch's memory-format switch)

    def once(self, record: bool, cpu: bool):
        if self.setup:
            self.setup()
        if self.reset_memory:
            self.reset_memory()
        if cpu:
            with PeakRSS() as m:
                t0 = time.perf_counter()
                self.call()
                dt = time.perf_counter() - t0
            mem = m.growth
        else:
            t0 = time.perf_counter()
            self.call()
            dt = time.perf_counter() - t0
            mem = self.device_peak() if self.device_peak else None
        if record:
            self.times.append(dt)
            self.memory.append(mem)

    def stats(self) -> dict:
        t = self.times
        mem = [m for m in self.memory if m is not None]
        return {"median_s": statistics.median(t), "min_s": min(t), "max_s": max(t), "n": len(t),
                "times_s": list(t), "peak_memory_bytes": max(mem) if mem else None}


def interleave(runners: list[Runner], warmup: int, repeats: int, cpu: bool) -> None:
    for r in range(warmup + repeats):
        for runner in runners:
            runner.once(record=r >= warmup, cpu=cpu)


def matmul_peak(dtype: str, n: int = 4096) -> float:
    """FLOP/s of a large jitted matmul: a practical peak of this device for ``dtype``."""
    import jax.numpy as jnp

    a = jnp.ones((n, n), dtype)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    t = []
    for _ in range(3):
        t0 = time.perf_counter()
        f(a).block_until_ready()
        t.append(time.perf_counter() - t0)
    return 2 * n ** 3 / min(t)


def _flops(compiled) -> float | None:
    """FLOPs of a compiled (or lowered) function by XLA's cost analysis."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return float(cost["flops"]) if cost and "flops" in cost else None


def nominal_flops(fn, *args) -> float | None:
    """The model's FLOPs with direct convolutions (Winograd executes fewer multiplications; the
    achieved FLOP/s is quoted against this nominal count, as for torch), from the unoptimised HLO."""
    from ssd_jax import winograd

    with winograd.conv_algorithm_scope("direct"):
        return _flops(jax.jit(fn).lower(*args))


def _jax_memory(compiled) -> int | None:
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.output_size_in_bytes + m.argument_size_in_bytes)
    except (AttributeError, NotImplementedError, TypeError):
        return None


# ------------------------------------------------------------------------------------------ models


def model_configs(unet: str) -> tuple[dict, dict]:
    """diffusers configs (VAE, UNet): ``full`` SD2 VAE + Marigold UNet, ``half`` with the UNet at
    half width, ``tiny`` the test configs (a smoke run of the harness, not a benchmark)."""
    from convert import reference_configs as rc
    from convert.reference_pair import half_width_unet

    if unet == "tiny":
        return rc.TINY_VAE, rc.TINY_UNET
    return rc.SD2_VAE, (rc.MARIGOLD_UNET if unet == "full" else half_width_unet(rc.MARIGOLD_UNET))


def build(unet: str, seed: int = 0):
    """(TorchSSD, jax params on device, SSDConfig) with the same weights."""

    from convert.reference_pair import reference_pair

    ref, params, config = reference_pair(*model_configs(unet), seed)
    params = jax.device_put(params)
    jax.block_until_ready(params)
    return ref, params, config


def forward_inputs(b: int, h: int, w: int, seed: int = 0, density: float = 0.01):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32)
    valid = rng.uniform(size=(b, h, w)) < density
    sparse = np.where(valid, rng.uniform(0.5, 20, (b, h, w)), 0).astype(np.float32)
    return rgb, sparse, valid


def compile_timed(jitted, fn, *args) -> tuple[object, dict]:
    """Lower and compile ``jitted(*args)``, timing each phase apart, with XLA's FLOPs and memory
    (``fn`` is the un-jitted function, for the nominal FLOP count)."""
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, {"trace_lower_s": t1 - t0, "compile_s": t2 - t1, "executed_flops": _flops(compiled),
                      "flops": nominal_flops(fn, *args), "xla_memory_bytes": _jax_memory(compiled)}


def jax_device_peak():
    """A reader of the device allocator's peak (None on CPU, where the resident set is sampled)."""
    dev = jax.devices()[0]
    return (lambda: dev.memory_stats().get("peak_bytes_in_use")) if dev.platform != "cpu" else None


def jax_forward(params, config, dtype: str, b: int, h: int, w: int) -> tuple[Runner, dict]:
    import jax.numpy as jnp

    from ssd_jax.pipeline import SSDModel

    model = SSDModel(config, dtype)
    rgb, sparse, valid = (jnp.asarray(x) for x in forward_inputs(b, h, w))
    compiled, info = compile_timed(jax.jit(model.predict), model.predict, params, rgb, sparse, valid, sparse, valid)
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


# ------------------------------------------------------------------------------------------ training


PAPER_OPTIM = SimpleNamespace(steps=20000, warmup_steps=100, final_lr_ratio=0.01, lr_decoder=3e-5, lr_unet=3e-6,
                              adam_b1=0.9, adam_b2=0.999, adam_eps=1e-8, weight_decay=1e-2, grad_clip=1.0,
                              accumulation=1)


def train_batch(b: int, h: int, w: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    valid = rng.uniform(size=(b, h, w)) < 0.95
    return {"rgb": rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32),
            "depth": np.where(valid, rng.uniform(0.5, 10, (b, h, w)), 0).astype(np.float32),
            "valid": valid, "sparse": valid & (rng.uniform(size=(b, h, w)) < 0.02)}


def jax_train(params, config, dtype: str, remat: bool, batch: dict) -> tuple[Runner, dict]:
    import jax.numpy as jnp

    from ssd_jax.optim import make_optimizer
    from ssd_jax.pipeline import SSDModel
    from ssd_jax.training import make_train_step, split_params

    model = SSDModel(config, dtype, remat)
    tx = make_optimizer(PAPER_OPTIM)
    trainable, frozen = split_params(params)
    trainable = jax.tree_util.tree_map(jnp.copy, trainable)  # donated below: keep the forward's params intact
    state = {"trainable": trainable, "opt": tx.init(trainable)}
    jb = {k: jnp.asarray(v) for k, v in batch.items()}
    step = make_train_step(model, tx)
    compiled, info = compile_timed(jax.jit(step, donate_argnums=(0, 1)), step, state["trainable"], state["opt"],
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


# ------------------------------------------------------------------------------------------ compile probe


def compile_probe(h: int, w: int, unet: str) -> dict:
    """Trace + compile the full forward from abstract params (no weights): a child process's figures."""
    import jax.numpy as jnp

    from convert.pipeline_folder import conditional_decoder_shapes
    from ssd_jax import compile_cache
    from ssd_jax.checkpoint import SSDConfig
    from ssd_jax.configs import config_from_dict
    from ssd_jax.modeling import param_shapes
    from ssd_jax.pipeline import SSDModel

    t_start = time.perf_counter()
    compile_cache.enable()
    vae_raw, unet_raw = model_configs(unet)
    vae_cfg, unet_cfg = config_from_dict(vae_raw), config_from_dict(unet_raw)
    config = SSDConfig(vae_cfg, unet_cfg)
    vae = param_shapes(vae_cfg)
    params = {"vae_encoder": {"encoder": vae["encoder"], "quant_conv": vae["quant_conv"]},
              "unet": param_shapes(unet_cfg), "conditional_decoder": conditional_decoder_shapes(vae_cfg),
              "text_embedding": jax.ShapeDtypeStruct((77, config.text_embedding_dim), jnp.float32)}
    rgb = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    sp, va = jax.ShapeDtypeStruct((1, h, w), jnp.float32), jax.ShapeDtypeStruct((1, h, w), jnp.bool_)
    t0 = time.perf_counter()
    lowered = jax.jit(SSDModel(config).predict).lower(params, rgb, sp, va, sp, va)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"setup_s": t0 - t_start, "trace_lower_s": t1 - t0, "compile_s": t2 - t1}


def second_process(h: int, w: int, unet: str) -> dict:
    """Two fresh processes sharing one empty persistent cache: the second should not recompile."""
    from ssd_jax import winograd

    runs = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, SSD_JAX_COMPILE_CACHE=cache)
        for _ in range(2):
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "eval.timing", "--compile-probe", f"{w}x{h}", "--unet", unet,
                                "--conv", winograd.conv_algorithm()],
                               env=env, capture_output=True, text=True, check=False)
            if r.returncode:
                raise SystemExit(f"compile probe failed:\n{r.stderr[-3000:]}")
            res = json.loads(r.stdout.strip().splitlines()[-1])
            res["process_wall_s"] = time.perf_counter() - t0
            runs.append(res)
    first, second = runs
    return {"size": f"{w}x{h}", "first": first, "second": second,
            "compile_ratio": second["compile_s"] / first["compile_s"],
            "trace_compile_ratio": (second["compile_s"] + second["trace_lower_s"]) / (first["compile_s"] + first["trace_lower_s"])}


# ------------------------------------------------------------------------------------------ report


def _ms(x):
    return f"{x * 1e3:.1f}" if x < 10 else f"{x * 1e3:.0f}"


def _gb(x):
    return "n/a" if x is None else f"{x / 2**30:.2f}"


def print_table(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    head = ("setting", "runner", "median ms", "min-max ms", "img/s", "peak GiB", "TFLOP/img", "TFLOP/s", "JAX/torch")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        s = r["stats"]
        print(" | ".join([r["setting"], r["runner"], _ms(s["median_s"]), f"{_ms(s['min_s'])}-{_ms(s['max_s'])}",
                          f"{r['batch'] / s['median_s']:.2f}", _gb(s["peak_memory_bytes"]),
                          "" if r.get("flops") is None else f"{r['flops'] / r['batch'] / 1e12:.2f}",
                          "" if r.get("flops") is None else f"{r['flops'] / s['median_s'] / 1e12:.3f}",
                          "" if r.get("ratio") is None else f"{r['ratio']:.3f}"]))


def _collect(setting: str, batch: int, runners: list[Runner], info: dict | None) -> list[dict]:
    torch_best = min((r for r in runners if r.name.startswith("torch")), key=lambda r: r.stats()["median_s"], default=None)
    rows = []
    for r in runners:
        row = {"setting": setting, "batch": batch, "runner": r.name, "stats": r.stats()}
        if r.name.startswith("jax"):
            row.update(info or {})
            if torch_best is not None:
                row["ratio"] = r.stats()["median_s"] / torch_best.stats()["median_s"]
                row["torch_best"] = torch_best.name
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.timing", description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", help="W x H list (default: 256x256,640x480 on CPU; 640x480,1216x352,768x480,256x256 on GPU)")
    ap.add_argument("--dtypes", help="float32,bfloat16 (default: float32 on CPU, both on GPU)")
    ap.add_argument("--batch-sizes", default="1", help="e.g. 1,2,4: images/s at each batch size")
    ap.add_argument("--warmup", type=int, default=2,
                    help="untimed calls per runner before the timed ones (default 2: on CPU, JAX's second "
                         "forward call still ran ~45%% slower than the later ones)")
    ap.add_argument("--repeats", type=int, help="timed calls per runner (default 3 on CPU, 20 on GPU)")
    ap.add_argument("--unet", choices=["full", "half", "tiny"], default="full",
                    help="forward: the UNet (half = half width; tiny = the test configs, a smoke run)")
    ap.add_argument("--torch-layouts", default="nchw,channels_last")
    ap.add_argument("--no-torch", action="store_true", help="JAX only")
    ap.add_argument("--no-forward", action="store_true", help="skip the forward benchmark")
    ap.add_argument("--train", action="store_true", help="also time one optimizer step")
    ap.add_argument("--train-size", default="256x256")
    ap.add_argument("--train-batch", type=int, default=1)
    ap.add_argument("--train-unet", choices=["full", "half", "tiny"],
                    help="default: half on CPU (two full optimizer states do not fit in 24 GB), full on GPU")
    ap.add_argument("--remat", action="store_true", help="train step with rematerialisation (both frameworks)")
    ap.add_argument("--second-process", action="store_true", help="compile time in a fresh process, cold vs cached")
    ap.add_argument("--compile-probe", metavar="WxH", help=argparse.SUPPRESS)
    ap.add_argument("--conv", choices=["auto", "direct", "winograd2", "winograd4"], default="auto",
                    help="JAX 3x3 conv algorithm (ssd_jax.winograd; auto = Winograd F(4x4,3x3) for large fp32 convs on CPU)")
    ap.add_argument("--json", type=Path, default=Path("timing.json"))
    args = ap.parse_args(argv)
    from ssd_jax import winograd

    winograd.set_conv_algorithm(args.conv)

    if args.compile_probe:
        (h, w), = _sizes(args.compile_probe)
        print(json.dumps(compile_probe(h, w, args.unet)))
        return 0

    import torch

    from ssd_jax import compile_cache

    compile_cache.enable()
    gpu = jax.default_backend() == "gpu"
    cpu_mode = not gpu
    if not gpu:
        torch.set_num_threads(os.cpu_count() or 1)
    sizes = _sizes(args.sizes or ("640x480,1216x352,768x480,256x256" if gpu else "256x256,640x480"))
    dtypes = (args.dtypes or ("float32,bfloat16" if gpu else "float32")).split(",")
    batches = [int(b) for b in args.batch_sizes.split(",")]
    repeats = args.repeats or (20 if gpu else 3)
    layouts = [] if args.no_torch else args.torch_layouts.split(",")
    report = {"machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                          "cpu_count": os.cpu_count(), "jax_backend": jax.default_backend(),
                          "device": str(jax.devices()[0].device_kind), "jax": jax.__version__, "torch": torch.__version__,
                          "torch_threads": torch.get_num_threads(), "jax_conv_algorithm": args.conv},
              "args": {k: str(v) for k, v in vars(args).items()}, "forward": [], "train": []}
    report["machine"]["matmul_peak_tflops"] = {d: matmul_peak(d) / 1e12 for d in dtypes}
    print(f"device: {report['machine']['device']} ({report['machine']['jax_backend']}), {os.cpu_count()} CPUs; "
          "measured matmul peak " + ", ".join(f"{d} {v:.2f} TFLOP/s" for d, v in report["machine"]["matmul_peak_tflops"].items()))

    if not args.no_forward:
        ref, params, config = build(args.unet)
        if gpu and not args.no_torch:
            ref.cuda()
        for (h, w) in sizes:
            for dtype in dtypes:
                for b in batches:
                    setting = f"{w}x{h} {dtype} b{b}"
                    jr, info = jax_forward(params, config, dtype, b, h, w)
                    runners = [jr] + [torch_forward(ref, dtype, b, h, w, lay) for lay in layouts]
                    interleave(runners, args.warmup, repeats, cpu_mode)
                    rows = _collect(setting, b, runners, info)
                    report["forward"] += rows
                    args.json.write_text(json.dumps(report, indent=2))  # partial results survive a crash
                    print_table(rows, f"forward {setting} (JAX compile {info['compile_s']:.1f} s, trace {info['trace_lower_s']:.1f} s)")
                    del jr, runners
        del ref, params
        import gc

        gc.collect()

    if args.train:
        (th, tw), = _sizes(args.train_size)
        unet = args.train_unet or ("full" if gpu else "half")
        ref, params, config = build(unet)
        if gpu and not args.no_torch:
            ref.cuda()
        batch = train_batch(args.train_batch, th, tw)
        fwd_layout = None  # torch's faster forward layout at this size, when measured
        for row in report["forward"]:
            if row["runner"].startswith("jax") and row.get("torch_best") and row["setting"].startswith(f"{tw}x{th} "):
                fwd_layout = row["torch_best"].split()[-1]
        for dtype in dtypes:
            setting = f"train {tw}x{th} {dtype} b{args.train_batch} unet={unet}{' remat' if args.remat else ''}"
            jr, info = jax_train(params, config, dtype, args.remat, batch)
            runners = [jr] + [torch_train(ref, dtype, args.remat, batch, lay)
                              for lay in ([fwd_layout] if fwd_layout else layouts[:1])]
            interleave(runners, args.warmup, repeats, cpu_mode)
            rows = _collect(setting, args.train_batch, runners, info)
            report["train"] += rows
            args.json.write_text(json.dumps(report, indent=2))
            print_table(rows, f"{setting} (JAX compile {info['compile_s']:.1f} s)")

    if args.second_process:
        h, w = sizes[0]
        res = second_process(h, w, args.unet)
        report["second_process"] = res
        print(f"\ncompile, fresh cache vs second process ({res['size']}): {res['first']['compile_s']:.1f} s -> "
              f"{res['second']['compile_s']:.2f} s (ratio {res['compile_ratio']:.3f}); trace+compile ratio "
              f"{res['trace_compile_ratio']:.3f}")

    args.json.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
