"""Runtime benchmark: the JAX pipeline against the torch reference, interleaved in one run.

    python -m speed.timing                                   # CPU defaults: 256x256 and 640x480, fp32
    python -m speed.timing --sizes 640x480,1216x352,768x480 --dtypes float32,bfloat16 --batch-sizes 1,2,4
    python -m speed.timing --train [--train-size 256x256] [--train-unet full|half] [--remat] [--train-alone]
    python -m speed.timing --second-process                  # compile time, cold vs persistent cache
    python -m speed.timing --methods ssd,marigold-dc [--dc-steps K]   # the paper's runtime table (Table 3)

Both sides hold the same random weights of the full SD2 VAE + Marigold UNet + D_C (no download).
A measured call is the whole single step on one batch at the processing resolution: E, the UNet,
D_C, the channel mean and the least-squares fit (JAX: one jitted function; torch:
``convert.torch_pipeline.TorchSSD`` under ``inference_mode``, NCHW and channels_last). JAX and
torch each run in their own worker process (``speed.workers``; ``--one-process`` to share
one), called in turn (JAX, torch, torch-CL, JAX, ...) after warm-up so that machine drift cancels;
the table gives the median, the mean (the paper's Table 3 reports means) and the spread (min-max)
per setting and the JAX/torch ratio of medians against
torch's faster layout. JAX compile time is reported apart. FLOPs come from XLA's cost analysis of
the compiled function; achieved FLOP/s = FLOPs / median latency, next to a measured matmul peak.
Peak memory: device allocator peaks on GPU; on CPU the resident-set growth of the worker during
the call. ``--train`` times one optimizer step (forward + backward + AdamW update, accumulation 1)
the same way; with ``--train-alone`` each timed step runs in a fresh process of its own, JAX and
torch in turns, for models whose two optimizer states do not fit in memory side by side.
``--methods ssd,marigold-dc`` adds Marigold-DC (``ssd_jax.marigold.predict_dc``, one jitted loop;
torch: ``convert.torch_marigold.TorchMarigoldDC``) on the same weights, one image, one member,
interleaved with SSD, and prints the runtime table: seconds per image of each, Marigold-DC at 50
steps (projected from ``--dc-steps`` where fewer are timed, marked), DC/SSD, and JAX/torch per
guided step. Every table is printed with the host it ran on (``speed.host``: CPU model, cores, the
ISA flags that decide the fast kernels, caches, XLA's and torch's measured matmul peaks), which
the JSON's ``machine`` records too. Results go to stdout and ``--json``. On CPU the run
re-executes itself once with the kept-heap malloc settings (``ssd_jax.runtime.host_malloc``) and,
unless it times a backward (``--train`` or Marigold-DC, which run faster with XLA's defaults), the
YNNPACK fusion flags (``ssd_jax.runtime.xla_cpu_flags``); both workers inherit them, and the
JSON's ``machine`` records them. ``SSD_JAX_DEFAULT_MALLOC=1`` and ``SSD_JAX_DEFAULT_XLA_FLAGS=1`` time the defaults instead.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ssd_jax.methods import differentiates as method_differentiates
from ssd_jax.runtime import cpu_process, host_malloc, xla_cpu_flags
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import size_arg, sizes_arg

from . import host, workers
from .runners import model_configs

METHODS = ("ssd", "marigold-dc")
DC_FULL_STEPS = 50  # Marigold-DC's default, as the paper timed it


def _methods(text: str) -> list[str]:
    methods = [m for m in text.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise SystemExit(f"error: --methods takes {', '.join(METHODS)} (comma-separated), got {text!r}")
    return methods


def interleave(runners: list, warmup: int, repeats: int, cpu: bool) -> None:
    """A B C A B C ...: ``warmup`` untimed rounds, then ``repeats`` recorded ones."""
    for r in range(warmup + repeats):
        for runner in runners:
            runner.once(cpu, record=r >= warmup)


# ------------------------------------------------------------------------------------------ compile probe


def compile_probe(h: int, w: int, unet: str) -> dict:
    """Trace + compile the full forward from abstract params (no weights): a child process's figures."""
    import jax
    import jax.numpy as jnp

    from ssd_jax.configs import SSDConfig, config_from_dict
    from ssd_jax.model import SSDModel
    from ssd_jax.params import inference_param_shapes
    from ssd_jax.runtime import compile_cache

    t_start = time.perf_counter()
    compile_cache.enable()
    vae_raw, unet_raw = model_configs(unet)
    vae_cfg, unet_cfg = config_from_dict(vae_raw), config_from_dict(unet_raw)
    config = SSDConfig(vae_cfg, unet_cfg)
    params = inference_param_shapes(config)
    rgb = jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)
    sp, va = jax.ShapeDtypeStruct((1, h, w), jnp.float32), jax.ShapeDtypeStruct((1, h, w), jnp.bool_)
    t0 = time.perf_counter()
    lowered = jax.jit(SSDModel(config).predict).lower(params, rgb, sp, va, sp, va)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"setup_s": t0 - t_start, "trace_lower_s": t1 - t0, "compile_s": t2 - t1}


def second_process(h: int, w: int, unet: str, conv: str, worker_env: dict) -> dict:
    """Two fresh processes sharing one empty persistent cache: the second should not recompile.
    ``worker_env`` (``--worker-env``) is set in both, as in the benchmark's workers."""
    runs = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, **worker_env, SSD_JAX_COMPILE_CACHE=cache)
        for _ in range(2):
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "speed.timing", "--compile-probe", f"{w}x{h}", "--unet", unet,
                                "--conv", conv],
                               env=env, capture_output=True, text=True, check=False)
            if r.returncode:
                raise SystemExit(f"compile probe failed:\n{r.stderr[-3000:]}")
            res = json.loads(r.stdout.strip().splitlines()[-1])
            res["process_wall_s"] = time.perf_counter() - t0
            runs.append(res)
    first, second = runs
    return {"size": f"{w}x{h}", "first": first, "second": second,
            "compile_ratio": second["compile_s"] / first["compile_s"],
            "trace_compile_ratio": ((second["compile_s"] + second["trace_lower_s"])
                                    / (first["compile_s"] + first["trace_lower_s"]))}


# ------------------------------------------------------------------------------------------ report


def _ms(x):
    return f"{x * 1e3:.1f}" if x < 10 else f"{x * 1e3:.0f}"


def _gb(x):
    return "n/a" if x is None else f"{x / 2**30:.2f}"


def print_table(rows: list[dict], title: str, host_line: str) -> None:
    """A table of timed runners under ``title`` and the host line (``speed.host.describe``)."""
    print(f"\n{title}\n{host_line}")
    head = ("setting", "runner", "median ms", "mean ms", "min-max ms", "img/s", "peak GiB", "TFLOP/img", "TFLOP/s",
            "JAX/torch")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        s = r["stats"]
        print(" | ".join([r["setting"], r["runner"], _ms(s["median_s"]), _ms(s["mean_s"]),
                          f"{_ms(s['min_s'])}-{_ms(s['max_s'])}",
                          f"{r['batch'] / s['median_s']:.2f}", _gb(s["peak_memory_bytes"]),
                          "" if r.get("flops") is None else f"{r['flops'] / r['batch'] / 1e12:.2f}",
                          "" if r.get("flops") is None else f"{r['flops'] / s['median_s'] / 1e12:.3f}",
                          "" if r.get("ratio") is None else f"{r['ratio']:.3f}"]))


def runtime_row(size: str, dtype: str, ssd_rows: list[dict] | None, dc_rows: list[dict], steps: int, cpu: bool) -> dict:
    """One row of the runtime table (the paper's Table 3) from one interleaved run: seconds per
    image of SSD and of Marigold-DC at 50 steps. Where fewer steps were timed, the 50-step time is
    projected as ``50 / steps`` times the measured run, an upper bound (E and the final D, run once
    per image, are counted in each step), and marked so. Memory: XLA's buffers (JAX), the device
    allocator's peak (GPU) or the worker process's peak resident set (CPU: all it holds, the
    weights of every method included)."""
    def pick(rows, prefix):
        found = [r for r in rows or [] if r["runner"].startswith(prefix)]
        return min(found, key=lambda r: r["stats"]["median_s"]) if found else None

    row = {"size": size, "dtype": dtype, "dc_steps_timed": steps, "projected": steps != DC_FULL_STEPS, "cpu": cpu}
    for framework in ("jax", "torch"):
        ssd, dc = pick(ssd_rows, framework), pick(dc_rows, framework)
        if dc is None:
            continue
        k = DC_FULL_STEPS / steps
        out = {"dc_runner": dc["runner"], "dc_per_step_median_s": dc["stats"]["median_s"] / steps,
               "dc_50_median_s": dc["stats"]["median_s"] * k, "dc_50_mean_s": dc["stats"]["mean_s"] * k,
               "dc_peak_memory_bytes": dc["stats"]["peak_memory_bytes"], "dc_peak_rss_bytes": max(
                   (x for x in dc["stats"]["peak_rss_bytes"] if x is not None), default=None),
               "dc_xla_memory_bytes": dc.get("xla_memory_bytes")}
        if ssd is not None:
            out.update(ssd_runner=ssd["runner"], ssd_median_s=ssd["stats"]["median_s"] / ssd["batch"],
                       ssd_mean_s=ssd["stats"]["mean_s"] / ssd["batch"])
            out["dc_over_ssd"] = out["dc_50_median_s"] / out["ssd_median_s"]
        row[framework] = out
    if "jax" in row and "torch" in row:
        row["jax_over_torch_dc_per_step"] = row["jax"]["dc_per_step_median_s"] / row["torch"]["dc_per_step_median_s"]
    return row


def _s(x):
    return "" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.1f}")


def print_runtime(rows: list[dict], host_line: str) -> None:
    """The runtime table: seconds per image, Marigold-DC at 50 steps (projected where marked)."""
    print("\nruntime, seconds per image (the paper's Table 3, RTX 4090: Marigold-DC 25 s, Marigold-SSD 0.38 s at "
          f"640x480, 66x); Marigold-DC at 50 steps, * = projected from the steps timed (an upper bound)\n{host_line}")
    head = ("size", "dtype", "framework", "SSD mean", "SSD median", "DC s/step", "DC 50 mean", "DC 50 median", "DC/SSD",
            "DC XLA GiB", "DC device peak GiB", "worker peak RSS GiB", "JAX/torch DC per step")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        mark = f"*({r['dc_steps_timed']})" if r["projected"] else ""
        for framework in ("jax", "torch"):
            if framework not in r:
                continue
            f = r[framework]
            ratio = r.get("jax_over_torch_dc_per_step") if framework == "jax" else None
            print(" | ".join([r["size"], r["dtype"], framework, _s(f.get("ssd_mean_s")), _s(f.get("ssd_median_s")),
                              _s(f["dc_per_step_median_s"]), _s(f["dc_50_mean_s"]) + mark,
                              _s(f["dc_50_median_s"]) + mark,
                              "" if "dc_over_ssd" not in f else f"{f['dc_over_ssd']:.1f}x",
                              "" if f["dc_xla_memory_bytes"] is None else _gb(f["dc_xla_memory_bytes"]),
                              "" if r["cpu"] else _gb(f["dc_peak_memory_bytes"]),
                              _gb(f["dc_peak_rss_bytes"]) if r["cpu"] else "",
                              "" if ratio is None else f"{ratio:.3f}"]))


def _collect(setting: str, batch: int, runners: list, info: dict | None) -> list[dict]:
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


def worker_envs(env: dict) -> tuple[dict, dict]:
    """The start-up environments added to the JAX and the torch worker: ``env`` and, on one GPU
    shared by two processes, no JAX preallocation (75% of its memory up front); the torch worker
    uses JAX only for parameter shapes, on the CPU."""
    jax_env = {"XLA_PYTHON_CLIENT_PREALLOCATE": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "false"), **env}
    return jax_env, {"JAX_PLATFORMS": "cpu", **env}


def open_workers(one_process: bool, env: dict):
    """(JAX worker, torch worker): two spawned processes with ``env`` added to both environments,
    or one ``LocalWorker`` for both."""
    if one_process:
        local = workers.LocalWorker()
        return local, local
    jax_env, torch_env = worker_envs(env)
    return workers.Worker("jax", jax_env), workers.Worker("torch", torch_env)


def train_in_turns(args, env: dict, env_keys: list, unet: str, dtype: str, size: tuple[int, int], layout: str | None,
                   torch_threads: int | None, cuda: bool, cpu: bool, repeats: int) -> tuple[list, dict]:
    """``--train-alone``: JAX, torch, JAX, ... each call of the train step in a fresh process of its
    own, one process at a time, so that only one framework's model, gradients and optimizer state
    are in memory (the full architecture on a 24 GB machine). Each process loads the same weights
    (saved once by a torch builder), runs ``args.warmup`` untimed steps and records one; JAX's first
    process compiles, the later ones load the executable from the persistent cache.
    ``layout``: torch's memory format (None: JAX alone). Returns ``(runners [JAX, torch], JAX
    compile info + the cached compile times)``."""
    h, w = size
    jax_env, torch_env = worker_envs(env)
    runners: dict[str, workers.RemoteRunner] = {}
    info: dict = {}
    with tempfile.TemporaryDirectory(prefix="ssd-jax-timing-") as folder:
        builder = workers.Worker("torch", torch_env)
        try:
            config = builder.request("build_torch", unet, 0, folder, False)
        finally:
            builder.close()
        for _ in range(repeats):
            for framework in ("jax", "torch") if layout else ("jax",):
                worker = workers.Worker(framework, jax_env if framework == "jax" else torch_env)
                try:
                    if framework == "jax":
                        worker.request("configure_jax", args.conv, env_keys)
                        worker.request("load_jax", folder, config)
                        name, built = worker.request("jax_train", dtype, args.remat, args.train_batch, h, w, False)
                        if info:
                            info["cached_compile_s"].append(built["compile_s"])
                        else:
                            info = {**built, "cached_compile_s": []}
                    else:
                        worker.request("configure_torch", torch_threads, env_keys)
                        worker.request("torch_reference", unet, 0, cuda)
                        name, _ = worker.request("torch_train", dtype, args.remat, args.train_batch, h, w, layout)
                    runner = runners.setdefault(framework, workers.RemoteRunner(name, None))
                    runner.worker = worker
                    for call in range(args.warmup + 1):
                        runner.once(cpu, record=call == args.warmup)
                finally:
                    worker.close()
    return list(runners.values()), info


def _env_pairs(items: list[str]) -> dict:
    env = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: --worker-env {item!r} is not KEY=VALUE")
        env[key] = value
    return env


def load_models(jax_worker, torch_worker, unet: str, cuda: bool, builder_env: dict, keep_torch: bool = True) -> None:
    """The same random weights in both workers (through a temporary folder of .npy files).
    ``torch_worker`` None (``--no-torch``): a torch process of its own (``builder_env`` added to
    its environment) builds them and exits before JAX loads them, so that no process holds the
    torch model while JAX runs (at 640x480 both do not fit in 24 GB); with one process for both
    (``--one-process``), ``keep_torch=False`` drops the torch model after the load instead."""
    builder = torch_worker or workers.Worker("torch", builder_env)
    with tempfile.TemporaryDirectory(prefix="ssd-jax-timing-") as folder:
        target = None if jax_worker is builder else folder
        try:
            config = builder.request("build_torch", unet, 0, target, cuda)
        finally:
            if torch_worker is None:
                builder.close()
        jax_worker.request("load_jax", target, config)
    if builder is jax_worker and not keep_torch:
        jax_worker.request("drop_torch_reference")


def remote(worker, built: tuple[str, dict | None]) -> tuple[workers.RemoteRunner, dict | None]:
    name, info = built
    return workers.RemoteRunner(name, None, worker=worker), info


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m speed.timing", description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=sizes_arg(8),
                    help="WxH list (default: 256x256,640x480 on CPU; 640x480,1216x352,768x480,256x256 on GPU)")
    ap.add_argument("--dtypes", help="float32,bfloat16 (default: float32 on CPU, both on GPU)")
    ap.add_argument("--batch-sizes", default="1", help="e.g. 1,2,4: images/s at each batch size (default: %(default)s)")
    ap.add_argument("--warmup", type=int, default=2,
                    help="untimed calls per runner before the timed ones (default 2: on CPU, JAX's second "
                         "forward call still ran ~45%% slower than the later ones)")
    ap.add_argument("--repeats", type=int, help="timed calls per runner (default 3 on CPU, 20 on GPU)")
    ap.add_argument("--unet", choices=["full", "half", "tiny"], default="full",
                    help="forward: the UNet (half = half width; tiny = the test configs, a smoke run; default: %(default)s)")
    ap.add_argument("--torch-layouts", default="nchw,channels_last",
                    help="torch memory formats to time, comma-separated (default: %(default)s)")
    ap.add_argument("--no-torch", action="store_true", help="JAX only")
    ap.add_argument("--methods", default="ssd",
                    help="forward: ssd and/or marigold-dc, comma-separated, timed in one interleaved run per setting "
                         "(marigold-dc: one image, one ensemble member, at batch size 1 only; default: %(default)s)")
    ap.add_argument("--dc-steps", type=int,
                    help=f"marigold-dc: guided steps to time (default: {DC_FULL_STEPS} on GPU, 1 on CPU; fewer than "
                         f"{DC_FULL_STEPS} gives a projected {DC_FULL_STEPS}-step time, marked so)")
    ap.add_argument("--one-process", action="store_true",
                    help="run JAX and torch in this one process instead of a worker process each")
    ap.add_argument("--worker-env", action="append", default=[], metavar="KEY=VALUE",
                    help="an environment variable for both worker processes from their start (repeatable), "
                         "e.g. GLIBC_TUNABLES=... or XLA_FLAGS=... (replacing the value they inherit on CPU); "
                         "also for --second-process's two processes")
    ap.add_argument("--no-forward", action="store_true", help="skip the forward benchmark")
    ap.add_argument("--train", action="store_true", help="also time one optimizer step")
    ap.add_argument("--train-size", type=size_arg(8), default="256x256", help="train step: image size WxH (default: %(default)s)")
    ap.add_argument("--train-batch", type=int, default=1, help="train step: batch size (default: %(default)s)")
    ap.add_argument("--train-unet", choices=["full", "half", "tiny"],
                    help="default: half on CPU (two full optimizer states do not fit in 24 GB side by side; "
                         "--train-alone runs the full one), full on GPU")
    ap.add_argument("--remat", action="store_true", help="train step with rematerialisation (both frameworks)")
    ap.add_argument("--train-alone", action="store_true",
                    help="train step: each timed step in a fresh process of its own, one framework at a time "
                         "(JAX, torch, JAX, ...), so that only one model with its optimizer state is in memory "
                         "(the full architecture on a 24 GB CPU machine: --train-unet full --train-size 128x128)")
    ap.add_argument("--second-process", action="store_true", help="compile time in a fresh process, cold vs cached")
    ap.add_argument("--compile-probe", type=size_arg(8), metavar="WxH", help=argparse.SUPPRESS)
    ap.add_argument("--conv", choices=["auto", "direct", "winograd2", "winograd4"], default="auto",
                    help="conv algorithm (ssd_jax.ops.conv_dispatch; auto: Winograd F(4x4,3x3) for large fp32 convs "
                         "on CPU; default: %(default)s)")
    ap.add_argument("--json", type=Path, default=Path("timing.json"), help="the report to write (default: %(default)s)")
    ap.add_argument("--verbose", action="store_true", help="also each CPU setting applied, and third-party INFO logs")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.verbose)

    if args.compile_probe:
        from ssd_jax.ops import conv_dispatch

        conv_dispatch.set_conv_algorithm(args.conv)
        (h, w) = args.compile_probe
        print(json.dumps(compile_probe(h, w, args.unet)))
        return 0

    env = _env_pairs(args.worker_env)
    _methods(args.methods)
    if args.dc_steps is not None and args.dc_steps < 1:
        raise SystemExit("error: --dc-steps must be >= 1")
    if env and args.one_process:
        raise SystemExit("error: --worker-env needs the worker processes (drop --one-process; set the "
                         "variables before starting Python instead)")
    if args.train_alone and (args.one_process or not args.train):
        raise SystemExit("error: --train-alone times the train step in processes of its own: it needs --train "
                         "and no --one-process")
    jax_worker, torch_worker = open_workers(args.one_process, env)
    try:
        benchmark(args, jax_worker, torch_worker, env)
    finally:
        jax_worker.close()
        if torch_worker is not jax_worker:
            torch_worker.close()
    print(f"\nwrote {args.json}")
    return 0


def _peak_labels(peaks: dict, machine: dict, gpu: bool) -> dict:
    """The matmul peaks keyed as the host line names them: XLA's with the setting it ran under
    (the YNN flags leave dots to XLA's own kernel, ~half YNNPACK's rate; on a GPU, JAX's default
    precision runs fp32 dots in TF32 where the GPU has it, torch's default does not)."""
    flags = machine.get("jax_worker_env", {}).get("XLA_FLAGS") or ""
    xla = "XLA (default precision)" if gpu else "XLA (YNN flags)" if xla_cpu_flags.SETTING in flags else "XLA"
    return {xla if framework == "XLA" else framework: per for framework, per in peaks.items()}


def benchmark(args, jax_worker, torch_worker, env: dict) -> None:
    machine = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
               "cpu_count": os.cpu_count(), "processes": "one" if args.one_process else "a JAX and a torch worker",
               "worker_env": env}
    env_keys = sorted({*env, "GLIBC_TUNABLES", host_malloc.OPT_OUT, "XLA_FLAGS", xla_cpu_flags.OPT_OUT})
    machine.update(jax_worker.request("configure_jax", args.conv, env_keys))
    gpu = machine["jax_backend"] == "gpu"
    cpu_mode = not gpu
    torch_threads = None if gpu else os.cpu_count() or 1
    machine.update(torch_worker.request("configure_torch", torch_threads, env_keys))
    cuda = gpu and not args.no_torch
    sizes = args.sizes or sizes_arg(8)("640x480,1216x352,768x480,256x256" if gpu else "256x256,640x480")
    dtypes = (args.dtypes or ("float32,bfloat16" if gpu else "float32")).split(",")
    batches = [int(b) for b in args.batch_sizes.split(",")]
    repeats = args.repeats or (20 if gpu else 3)
    layouts = [] if args.no_torch else args.torch_layouts.split(",")
    workers = [jax_worker] if jax_worker is torch_worker else [jax_worker, torch_worker]
    builder_env = worker_envs(env)[1]
    if args.no_torch and jax_worker is not torch_worker:
        torch_worker.close()  # its versions are recorded; the weights are built by a process that exits
        torch_worker, workers = None, [jax_worker]
        machine["processes"] = "a JAX worker (the weights built by a torch process that exits)"
    report = {"machine": machine, "args": {k: str(v) for k, v in vars(args).items()}, "forward": [], "marigold_dc": [],
              "runtime": [], "train": []}
    methods = _methods(args.methods)
    machine["host"] = host.cpu_record()
    peaks = {"XLA": {d: jax_worker.request("matmul_peak", d) / 1e12 for d in dtypes}}
    if not args.no_torch:
        peaks["torch"] = {d: torch_worker.request("torch_matmul_peak", d, cuda) / 1e12 for d in dtypes}
    machine["matmul_peak_tflops"] = peaks
    machine["host_line"] = host_line = host.describe(machine["host"], _peak_labels(peaks, machine, gpu),
                                                     machine["device"] if gpu else None)
    print(f"device: {machine['device']} ({machine['jax_backend']}), {machine['processes']}\n{host_line}")

    def run(setting: str, batch: int, runners: list, info: dict | None) -> list[dict]:
        interleave(runners, args.warmup, repeats, cpu_mode)
        for worker in workers:
            worker.request("drop_runners")
        return _collect(setting, batch, runners, info)

    if not args.no_forward:
        load_models(jax_worker, torch_worker, args.unet, cuda, builder_env, keep_torch=not args.no_torch)
        dc_steps = args.dc_steps or (DC_FULL_STEPS if gpu else 1)
        for (h, w) in sizes:
            for dtype in dtypes:
                for b in batches:
                    setting = f"{w}x{h} {dtype} b{b}"
                    groups = []  # (runners, info) of each method, all timed in one interleaved run
                    if "ssd" in methods:
                        jr, info = remote(jax_worker, jax_worker.request("jax_forward", dtype, b, h, w))
                        groups.append(("ssd", [jr] + [remote(torch_worker, torch_worker.request(
                            "torch_forward", dtype, b, h, w, lay))[0] for lay in layouts], info))
                    if "marigold-dc" in methods and b == 1:  # per image, as the paper's Table 3
                        jr, info = remote(jax_worker, jax_worker.request("jax_marigold_dc", dtype, h, w, dc_steps))
                        groups.append(("marigold-dc", [jr] + [remote(torch_worker, torch_worker.request(
                            "torch_marigold_dc", dtype, h, w, lay, dc_steps))[0] for lay in layouts], info))
                    if not groups:
                        continue
                    interleave([r for _, runners, _ in groups for r in runners], args.warmup, repeats, cpu_mode)
                    for worker in workers:
                        worker.request("drop_runners")
                    rows = {}
                    for method, runners, info in groups:
                        label = setting if method == "ssd" else f"{setting} marigold-dc {dc_steps} step(s)"
                        rows[method] = _collect(label, b, runners, info)
                        report["forward" if method == "ssd" else "marigold_dc"] += rows[method]
                        remat = {True: ", D rematerialised", False: ", D's activations kept"}.get(info.get("d_remat"), "")
                        print_table(rows[method], f"forward {label} (JAX compile {info['compile_s']:.1f} s, "
                                                  f"trace {info['trace_lower_s']:.1f} s, XLA memory "
                                                  f"{_gb(info.get('xla_memory_bytes'))} GiB{remat})", host_line)
                    if "marigold-dc" in rows:
                        report["runtime"].append(runtime_row(f"{w}x{h}", dtype, rows.get("ssd"), rows["marigold-dc"],
                                                             dc_steps, cpu_mode))
                    args.json.write_text(json.dumps(report, indent=2))  # partial results survive a crash
        if report["runtime"]:
            print_runtime(report["runtime"], host_line)
        for worker in workers:
            worker.request("drop_models")

    if args.train:
        (train_h, train_w) = args.train_size
        unet = args.train_unet or ("full" if gpu else "half")
        if args.train_alone:
            for worker in workers:  # what they freed stays in their heap (the kept-heap malloc): they exit
                worker.close()
        else:
            load_models(jax_worker, torch_worker, unet, cuda, builder_env, keep_torch=not args.no_torch)
        b = args.train_batch
        fwd_layout = None  # torch's faster forward layout at this size, when measured
        for row in report["forward"]:
            if row["runner"].startswith("jax") and row.get("torch_best") and row["setting"].startswith(f"{train_w}x{train_h} "):
                fwd_layout = row["torch_best"].split()[-1]
        for dtype in dtypes:
            setting = (f"train {train_w}x{train_h} {dtype} b{b} unet={unet}{' remat' if args.remat else ''}"
                       f"{' alone' if args.train_alone else ''}")
            if args.train_alone:
                runners, info = train_in_turns(args, env, env_keys, unet, dtype, (train_h, train_w),
                                               fwd_layout or (layouts[:1] or [None])[0], torch_threads, cuda,
                                               cpu_mode, repeats)
                rows = _collect(setting, b, runners, info)
            else:
                jr, info = remote(jax_worker, jax_worker.request("jax_train", dtype, args.remat, b, train_h, train_w))
                runners = [jr] + [remote(torch_worker, torch_worker.request("torch_train", dtype, args.remat, b, train_h,
                                                                            train_w, lay))[0]
                                  for lay in ([fwd_layout] if fwd_layout else layouts[:1])]
                rows = run(setting, b, runners, info)
            report["train"] += rows
            args.json.write_text(json.dumps(report, indent=2))
            cached = "".join(f", {t:.1f} s cached" for t in info.get("cached_compile_s", []))
            print_table(rows, f"{setting} (JAX compile {info['compile_s']:.1f} s{cached})", host_line)

    if args.second_process:
        h, w = sizes[0]
        res = second_process(h, w, args.unet, args.conv, env)
        report["second_process"] = res
        print(f"\ncompile, fresh cache vs second process ({res['size']}): {res['first']['compile_s']:.1f} s -> "
              f"{res['second']['compile_s']:.2f} s (ratio {res['compile_ratio']:.3f}); trace+compile ratio "
              f"{res['trace_compile_ratio']:.3f}\n{host_line}")

    args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    known = build_parser().parse_known_args()[0]
    differentiates = known.train or any(method_differentiates(m) for m in known.methods.split(","))
    cpu_process.reexec_with_cpu_settings(differentiates=differentiates, verbose=known.verbose)
    sys.exit(main())
