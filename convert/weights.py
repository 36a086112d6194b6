"""Strict mapping between a torch ``state_dict`` (diffusers names) and Flax params.

The Flax modules use diffusers' names, with integer list indices kept in the module name
(``down_blocks.0`` / ``resnets.1``), so a Flax path joined with '.' is the torch key, up to the
leaf: ``kernel`` <-> ``weight`` (conv OIHW <-> HWIO, Linear (out, in) <-> (in, out)),
``scale`` <-> ``weight`` (norms), ``bias`` <-> ``bias``.
"""

from __future__ import annotations

import re
from typing import Any, Callable, Mapping

import numpy as np
from flax import traverse_util


class NonFiniteWeightsError(ValueError):
    """Weights holding NaN or inf: a corrupt or diverged checkpoint, refused at conversion."""


class CheckpointMismatchError(ValueError):
    """A checkpoint does not fit the model: lists every missing, unexpected and mis-shaped key."""

    def __init__(self, what: str, missing=(), unexpected=(), misshaped=()):
        self.missing, self.unexpected, self.misshaped = list(missing), list(unexpected), list(misshaped)
        lines = [f"{what} does not match the model config:"]
        for title, items in (("missing", self.missing), ("unexpected", self.unexpected),
                             ("mis-shaped", self.misshaped)):
            if items:
                shown = items[:50] + ([f"... and {len(items) - 50} more"] if len(items) > 50 else [])
                lines.append(f"  {len(items)} {title} key(s):")
                lines.extend(f"    {k}" for k in shown)
        super().__init__("\n".join(lines))


# Old diffusers names of the VAE's mid-block attention, renamed on load as diffusers does.
_LEGACY_ATTENTION = {"query": "to_q", "key": "to_k", "value": "to_v", "proj_attn": "to_out.0"}
_LEGACY_RE = re.compile(r"^(.*attentions\.\d+)\.(query|key|value|proj_attn)\.(weight|bias)$")


def torch_key(path: tuple[str, ...]) -> str:
    """Flax param path -> torch state_dict key."""
    leaf = {"kernel": "weight", "scale": "weight"}.get(path[-1], path[-1])
    return ".".join(path[:-1] + (leaf,))


def to_flax_layout(path: tuple[str, ...], w: np.ndarray) -> np.ndarray:
    if path[-1] == "kernel":
        if w.ndim == 4:
            return np.transpose(w, (2, 3, 1, 0))  # OIHW -> HWIO
        if w.ndim == 2:
            return np.transpose(w)  # (out, in) -> (in, out)
    return w


def torch_shape(path: tuple[str, ...], shape: tuple[int, ...]) -> tuple[int, ...]:
    """The torch layout's shape of a Flax param of ``shape`` (nothing allocated: a config may
    claim a shape far too large to hold)."""
    shape = tuple(shape)
    if path[-1] == "kernel" and len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])
    if path[-1] == "kernel" and len(shape) == 2:
        return shape[::-1]
    return shape


def to_torch_layout(path: tuple[str, ...], w: np.ndarray) -> np.ndarray:
    if path[-1] == "kernel":
        if w.ndim == 4:
            return np.transpose(w, (3, 2, 0, 1))  # HWIO -> OIHW
        if w.ndim == 2:
            return np.transpose(w)
    return w


def _rename_legacy(keys, expected: set[str]) -> dict[str, str]:
    """torch key -> key to use, renaming deprecated attention names when the new name is expected."""
    out = {}
    for k in keys:
        m = _LEGACY_RE.match(k)
        if m and k not in expected:
            new = f"{m.group(1)}.{_LEGACY_ATTENTION[m.group(2)]}.{m.group(3)}"
            if new in expected:
                out[k] = new
                continue
        out[k] = k
    return out


def torch_to_flax(state: Mapping[str, Any], target: Mapping, what: str = "checkpoint",
                  dtype: np.dtype | None = np.float32, loader: Callable[[str], np.ndarray] | None = None) -> dict:
    """Fill the Flax param tree ``target`` (arrays or ShapeDtypeStructs) from ``state``.

    ``state`` maps torch key -> array (or anything when ``loader`` reads the tensor by key, so a
    large checkpoint is read one tensor at a time). Every Flax param must be filled and every
    tensor used exactly once, with matching shapes; otherwise one :class:`CheckpointMismatchError`
    lists all problems. Tensors are cast to ``dtype`` (None keeps the stored dtype).
    """
    flat_target = traverse_util.flatten_dict(dict(target))
    by_key = {torch_key(p): p for p in flat_target}
    if len(by_key) != len(flat_target):
        raise AssertionError("two Flax params map to one torch key")
    renamed = _rename_legacy(state.keys(), set(by_key))
    used_as = {}
    unexpected, misshaped = [], []
    for src, key in renamed.items():
        if key not in by_key:
            unexpected.append(src)
        elif key in used_as:
            unexpected.append(f"{src} (duplicate of {used_as[key]})")
        else:
            used_as[key] = src
    missing = sorted(k for k in by_key if k not in used_as)
    out, nonfinite = {}, []
    for key, src in used_as.items():
        path = by_key[key]
        w = np.asarray(loader(src) if loader is not None else state[src])
        w = to_flax_layout(path, w)
        want = tuple(flat_target[path].shape)
        if tuple(w.shape) != want:
            misshaped.append(f"{src}: checkpoint {tuple(to_torch_layout(path, w).shape)}, model {torch_shape(path, want)}")
            continue
        if dtype is not None and w.dtype != dtype:
            w = w.astype(dtype)
        if np.issubdtype(w.dtype, np.floating) and not np.all(np.isfinite(w)):
            nonfinite.append(f"{src} ({int((~np.isfinite(w)).sum())} of {w.size})")
        out[path] = np.ascontiguousarray(w)
    if missing or unexpected or misshaped:
        raise CheckpointMismatchError(what, missing, sorted(unexpected), sorted(misshaped))
    if nonfinite:
        raise NonFiniteWeightsError(f"{what}: NaN or inf in {len(nonfinite)} tensor(s): {', '.join(sorted(nonfinite)[:5])}"
                                    + (" ..." if len(nonfinite) > 5 else ""))
    return traverse_util.unflatten_dict(out)


def flax_to_torch(params: Mapping, dtype: np.dtype | None = None) -> dict[str, np.ndarray]:
    """Flax param tree -> torch-layout ``{key: array}`` (contiguous numpy)."""
    out = {}
    for path, w in traverse_util.flatten_dict(dict(params)).items():
        w = to_torch_layout(path, np.asarray(w))
        if dtype is not None:
            w = w.astype(dtype)
        out[torch_key(path)] = np.ascontiguousarray(w)
    return out


def check_params(params: Mapping, target: Mapping, what: str = "params") -> None:
    """Raise :class:`CheckpointMismatchError` unless ``params`` has exactly ``target``'s paths and shapes."""
    have = traverse_util.flatten_dict(dict(params))
    want = traverse_util.flatten_dict(dict(target))
    missing = sorted(torch_key(p) for p in want if p not in have)
    unexpected = sorted(torch_key(p) for p in have if p not in want)
    misshaped = sorted(f"{torch_key(p)}: given {tuple(np.shape(have[p]))}, model {tuple(want[p].shape)}"
                       for p in want if p in have and tuple(np.shape(have[p])) != tuple(want[p].shape))
    if missing or unexpected or misshaped:
        raise CheckpointMismatchError(what, missing, unexpected, misshaped)
