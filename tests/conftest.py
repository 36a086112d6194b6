import os
import sys
from pathlib import Path

import jax
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# Parity tests hold on GPU/TPU too: no TF32 / bf16 matmul passes.
jax.config.update("jax_default_matmul_precision", "highest")


@pytest.fixture(autouse=True)
def _highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    import torch

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    yield




@pytest.fixture(autouse=True, scope="session")
def _compile_cache(tmp_path_factory):
    """CLIs run by the tests share one persistent compilation cache, private to this session."""
    os.environ["SSD_JAX_COMPILE_CACHE"] = str(tmp_path_factory.mktemp("xla_cache"))
    yield
