"""The command-line entry points' CPU re-run: when the kept heap and the YNNPACK flags apply, that
the kept heap removes XLA:CPU's per-call page faults and that the flags leave YNNPACK no dot or
reduce."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from ssd_jax.runtime import cpu_process, host_malloc, xla_cpu_flags

ROOT = Path(__file__).resolve().parents[1]


def test_kept_heap_environment_applies_only_where_it_should():
    base = {"PATH": "/bin", "HOME": "/root"}
    env = host_malloc.kept_heap_environment(base, (2, 36), on_cpu=True)
    assert env == {**base, "GLIBC_TUNABLES": host_malloc.TUNABLES + host_malloc.HUGETLB}
    assert "mmap_max=0" in env["GLIBC_TUNABLES"] and base == {"PATH": "/bin", "HOME": "/root"}
    # glibc without the hugetlb tunable (< 2.35) gets the rest.
    assert host_malloc.kept_heap_environment(base, (2, 31), True)["GLIBC_TUNABLES"] == host_malloc.TUNABLES
    # Nothing changes: not glibc, glibc without tunables, an accelerator, the user's own tunables
    # (or this module's after the re-run), or the opt-out.
    assert host_malloc.kept_heap_environment(base, None, True) is None
    assert host_malloc.kept_heap_environment(base, (2, 25), True) is None
    assert host_malloc.kept_heap_environment(base, (2, 36), False) is None
    assert host_malloc.kept_heap_environment({**base, "GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, (2, 36), True) is None
    assert host_malloc.kept_heap_environment({**base, host_malloc.OPT_OUT: "1"}, (2, 36), True) is None
    assert host_malloc.kept_heap_environment({**base, host_malloc.OPT_OUT: "0"}, (2, 36), True) is not None


def test_jax_platform_guess(monkeypatch):
    assert host_malloc.jax_runs_on_cpu({"JAX_PLATFORMS": "cpu"})
    assert not host_malloc.jax_runs_on_cpu({"JAX_PLATFORMS": "cuda,cpu"})

    def installed(name):
        if name == "jax-cuda12-plugin":
            return object()
        raise host_malloc.importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(host_malloc.importlib.metadata, "distribution", installed)
    assert not host_malloc.jax_runs_on_cpu({})
    assert host_malloc.jax_runs_on_cpu({"JAX_PLATFORMS": "cpu"})


# A jitted function with a 64 MB temporary (the transposed input), above glibc's largest dynamic
# mmap threshold (32 MB): by default every call maps and faults it in again.
PROBE = textwrap.dedent("""
    import json, os, resource, sys
    import jax, jax.numpy as jnp  # imported, as by the entry points, but no backend started yet
    from ssd_jax.runtime import cpu_process
    print(json.dumps({"pid": os.getpid(), "tunables": os.environ.get("GLIBC_TUNABLES")}), flush=True)
    cpu_process.reexec_with_cpu_settings(verbose="--verbose" in sys.argv)
    f = jax.jit(lambda y, w: jnp.sum((y.T + 1.0) @ w))
    y, w = jnp.ones((4096, 4096)), jnp.ones((4096, 2))
    compiled = f.lower(y, w).compile()
    temp = compiled.memory_analysis().temp_size_in_bytes
    ynn_fusions = compiled.as_text().count("__ynn_fusion")
    faults = []
    for _ in range(4):
        r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        jax.block_until_ready(f(y, w))
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
    print(json.dumps({"pid": os.getpid(), "argv": sys.argv[1:], "tunables": os.environ.get("GLIBC_TUNABLES"),
                      "xla_flags": os.environ.get("XLA_FLAGS"), "ynn_fusions": ynn_fusions,
                      "temp_pages": temp // 4096, "faults": faults}))
""")


def _probe(tmp_path, *args, **env):
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    environ = {k: v for k, v in os.environ.items()
               if k not in ("GLIBC_TUNABLES", host_malloc.OPT_OUT, "XLA_FLAGS", xla_cpu_flags.OPT_OUT)}
    environ.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **env)
    run = subprocess.run([sys.executable, str(script), "--an", "argument", *args], env=environ, capture_output=True,
                         text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = [json.loads(line) for line in run.stdout.strip().splitlines()]
    return lines, run.stderr


@pytest.mark.skipif(host_malloc.glibc_version() is None or host_malloc.glibc_version() < (2, 26),
                    reason="glibc malloc tunables only")
def test_reexec_keeps_the_heap_and_stops_the_page_faults(tmp_path):
    (parent, child, kept), stderr = _probe(tmp_path)
    # The same process (exec, not a child) with the tunables, its arguments kept.
    assert parent["tunables"] is None and parent["pid"] == child["pid"] == kept["pid"]
    ours = [line for line in stderr.splitlines() if line.startswith("ssd-jax:")]
    assert len(ours) == 1 and "restarting once" in ours[0] and host_malloc.OPT_OUT in ours[0] and len(ours[0]) < 120
    assert kept["tunables"].startswith(host_malloc.TUNABLES) and kept["argv"] == ["--an", "argument"]
    assert kept["temp_pages"] >= 16384  # the 64 MB temporary
    (_, default), stderr = _probe(tmp_path, **{host_malloc.OPT_OUT: "1"})  # XLA_FLAGS only: set in-process
    assert default["tunables"] is None and "restarting" not in stderr
    # glibc's default faults the temporary in on every call; the kept heap reuses it.
    assert min(default["faults"][1:]) > default["temp_pages"] // 2
    assert max(kept["faults"][1:]) < kept["temp_pages"] // 20


def test_ynn_flags_environment_applies_only_where_it_should():
    base = {"PATH": "/bin"}
    assert xla_cpu_flags.ynn_flags_environment(base, on_cpu=True) == {**base, "XLA_FLAGS": xla_cpu_flags.SETTING}
    mine = {**base, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert xla_cpu_flags.ynn_flags_environment(mine, True)["XLA_FLAGS"] == (
        "--xla_force_host_platform_device_count=2 " + xla_cpu_flags.SETTING)
    assert xla_cpu_flags.ynn_flags_environment(base, on_cpu=False) is None
    chosen = {**base, "XLA_FLAGS": f"{xla_cpu_flags.YNN_FUSION_FLAG}=+reduce"}  # the user's own choice stays
    assert xla_cpu_flags.ynn_flags_environment(chosen, True) is None
    assert xla_cpu_flags.ynn_flags_environment({**base, xla_cpu_flags.OPT_OUT: "1"}, True) is None
    assert xla_cpu_flags.ynn_flags_environment({**base, xla_cpu_flags.OPT_OUT: "0"}, True) is not None


def test_cpu_environment_adds_each_missing_setting_once():
    env, added = cpu_process.cpu_environment({"JAX_PLATFORMS": "cpu"})
    assert any(line.startswith("XLA_FLAGS+=") for line in added)
    assert cpu_process.cpu_environment(env) == (env, [])  # a re-run adds nothing: no second exec
    heap_only, added = cpu_process.cpu_environment({"JAX_PLATFORMS": "cpu"}, differentiates=True)  # train.run
    assert "XLA_FLAGS" not in heap_only and not any(line.startswith("XLA_FLAGS") for line in added)
    assert cpu_process.cpu_environment({"JAX_PLATFORMS": "cuda"}) == ({"JAX_PLATFORMS": "cuda"}, [])


def test_the_ynn_flags_leave_ynnpack_no_dot_or_reduce(tmp_path):
    (first, kept), stderr = _probe(tmp_path, **{host_malloc.OPT_OUT: "1"})  # no re-run: set in this process, silently
    assert "ssd-jax:" not in stderr and first["pid"] == kept["pid"]
    (_, verbose), stderr = _probe(tmp_path, "--verbose", **{host_malloc.OPT_OUT: "1"})  # --verbose names it
    assert "ssd-jax: using XLA_FLAGS+=" in stderr and "re-running" not in stderr
    assert xla_cpu_flags.SETTING in kept["xla_flags"] and kept["ynn_fusions"] == 0  # and XLA took it
    (_, default), stderr = _probe(tmp_path, **{host_malloc.OPT_OUT: "1", xla_cpu_flags.OPT_OUT: "1"})
    assert "restarting" not in stderr and default["xla_flags"] is None
    assert default["ynn_fusions"] >= 1  # XLA's default hands YNNPACK the dot and the sum


def test_differentiating_processes_keep_xla_defaults():
    from ssd_jax import methods

    assert [m for m in methods.names() if methods.differentiates(m)] == ["marigold-dc"]
    assert not methods.differentiates("interpolation")  # eval.run's method without a model
    env = {"JAX_PLATFORMS": "cpu", host_malloc.OPT_OUT: "1"}
    assert cpu_process.cpu_environment(env, differentiates=True) == (env, [])


@pytest.mark.parametrize("module, args, flags", [
    ("ssd_jax.infer", ["--method", "ssd"], True),
    ("ssd_jax.infer", ["--method", "marigold-dc"], False),
    ("eval.run", ["--method", "marigold-dc"], False),
    ("speed.timing", ["--methods", "ssd"], True),
    ("speed.timing", ["--methods", "ssd,marigold-dc"], False),
    ("speed.timing", ["--train"], False),
])
def test_entry_points_set_the_ynn_flags_unless_they_differentiate(tmp_path, module, args, flags):
    """Each entry point decides from its own command line, once it is checked and before JAX starts
    (here it then fails on a missing checkpoint or dataset, or a bad option value, after the
    decision); ``--verbose`` names what it set."""
    from PIL import Image

    missing = str(tmp_path / "missing")
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "img.png")
    np.save(tmp_path / "sparse.npy", np.ones((8, 8), np.float32))
    rest = {"ssd_jax.infer": ["--checkpoint", missing, "--image", "img.png", "--sparse", "sparse.npy", "--out", "d.npy"],
            "eval.run": ["--data", missing, "--out", str(tmp_path / "out")],
            "speed.timing": ["--dc-steps", "0"]}[module] + ["--verbose"]
    environ = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_cpu_flags.OPT_OUT)}
    environ.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **{host_malloc.OPT_OUT: "1"})
    run = subprocess.run([sys.executable, "-m", module, *args, *rest], env=environ, capture_output=True, text=True,
                         timeout=300, check=False, cwd=tmp_path)
    assert run.returncode != 0 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert ("using XLA_FLAGS+=" in run.stderr) == flags, run.stderr[-2000:]
