import importlib.util
import os
import sys
from pathlib import Path

# The suite compiles far more than it runs, so its XLA skips LLVM's optimisation of the code it
# generates for fusions (dots and convolutions are library calls, untouched): the tiny models'
# tests take about a quarter less time, with the same results within float rounding. Set before
# JAX starts its backend; the commands the tests run inherit it.
# XLA_FLAGS=--xla_backend_optimization_level=N of your own is kept.
_OPT = "--xla_backend_optimization_level"
if _OPT not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_OPT}=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# Parity tests hold on GPU/TPU too: no TF32 / bf16 matmul passes.
jax.config.update("jax_default_matmul_precision", "highest")


@pytest.fixture(autouse=True)
def _highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    """torch on every core, where torch is installed (the ``core`` tests also run without it)."""
    if importlib.util.find_spec("torch") is not None:
        import torch

        torch.set_num_threads(max(1, os.cpu_count() or 1))
    yield



@pytest.fixture(autouse=True, scope="session")
def _compile_cache(tmp_path_factory):
    """The tests and the CLIs they run share one persistent compilation cache, private to this
    session (and shared by its pytest-xdist workers: JAX writes each entry whole), so that a
    computation compiled by one test is loaded by the next one that builds it again."""
    from ssd_jax.runtime import compile_cache

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    cache = root / "xla_cache"
    cache.mkdir(exist_ok=True)
    os.environ["SSD_JAX_COMPILE_CACHE"] = str(cache)
    compile_cache.enable(cache)
    yield


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``-n 2 --dist loadgroup``), the full-size tests run one after another on
    one worker: two full-size models at once would not fit in this machine's memory (xdist starts
    that group first, its scope holding the most tests). The rest run longest kind first: the
    command-line tests (subprocesses, up to minutes each), then the parity tests, then the unit
    tests, which fill both workers' ends of the run evenly (in file order, a 4-minute CLI test
    could start last while the other worker sat idle)."""
    for item in items:
        if item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.xdist_group("full-size"))
    items.sort(key=lambda item: 0 if item.get_closest_marker("cli") else 1 if item.get_closest_marker("parity") else 2)


@pytest.fixture
def small_disk(tmp_path):
    """``small_disk(kib) -> folder``: a real filesystem of that size (a tmpfs), unmounted after the
    test. Needs root and mount(8), as on this project's CI machines; elsewhere the test is skipped
    (the ENOSPC injection test still covers the code path)."""
    import shutil
    import subprocess

    mounted = []

    def make(kib: int) -> Path:
        folder = tmp_path / f"disk{len(mounted)}"
        folder.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(folder)],
                           capture_output=True, text=True) if shutil.which("mount") else None
        if r is None or r.returncode:
            pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() if r else 'no mount(8)'})")
        mounted.append(folder)
        return folder

    yield make
    for folder in mounted:
        subprocess.run(["umount", "-l", str(folder)], check=False)


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder on a read-only filesystem (a tmpfs mounted ``ro``): every write there fails with
    EROFS, for root too, as an unwritable folder does for a user. Needs root and mount(8), as on
    this project's CI machines; elsewhere the test is skipped."""
    import shutil
    import subprocess

    folder = tmp_path / "read_only"
    folder.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(folder)],
                       capture_output=True, text=True) if shutil.which("mount") else None
    if r is None or r.returncode:
        pytest.skip(f"cannot mount a read-only tmpfs here ({r.stderr.strip() if r else 'no mount(8)'})")
    yield folder
    subprocess.run(["umount", "-l", str(folder)], check=False)
