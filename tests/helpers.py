"""Shared test helpers: porting a torch module's weights onto a Flax module."""

import jax
import numpy as np

from convert.torch_models import state_dict_numpy
from convert.weights import torch_to_flax


def port(torch_module, flax_module, *example_inputs, method=None) -> dict:
    """Flax params for ``flax_module`` filled strictly from ``torch_module``'s state_dict."""
    shapes = jax.eval_shape(lambda: flax_module.init(jax.random.PRNGKey(0), *example_inputs, method=method))["params"]
    return torch_to_flax(state_dict_numpy(torch_module), shapes)


def rel_err(got, ref) -> float:
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    assert got.shape == ref.shape, (got.shape, ref.shape)
    return float(np.abs(got - ref).max() / np.abs(ref).max())
