"""The frameworks of ``speed.timing``, each in its own spawned worker process.

The benchmark interleaves calls (JAX, torch, torch channels_last, JAX, ...) one at a time, so the
worker that is not called sits idle in a pipe read. A process each keeps the frameworks' thread
pools, allocators and imports apart, as users run them, and lets ``--worker-env`` give both the
same start-up environment (e.g. glibc malloc tunables: on CPU, JAX's time there is mostly page
faults, which a separate process alone does not remove; see the README). ``LocalWorker`` hosts
both in the calling process instead (``--one-process``, to compare).

Weights: the torch worker builds the random-weight reference pair and writes the Flax params, one
``.npy`` per leaf, to a folder that the JAX worker then loads (never torch in the JAX process).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import multiprocessing
import os
import traceback
from pathlib import Path

import numpy as np
from flax import traverse_util

from . import runners as tr


class WorkerError(RuntimeError):
    """A worker's command raised, or the worker died (e.g. killed for memory)."""


# ------------------------------------------------------------------------------------------ commands
# Each runs inside a worker: ``state`` is that worker's dict (models, params, runners).


def configure_jax(state: dict, conv: str, env_keys: list) -> dict:
    """The conv algorithm and the persistent cache; returns the device, versions and the values
    of ``env_keys`` as this worker sees them."""
    import jax

    from ssd_jax.ops import conv_dispatch
    from ssd_jax.runtime import compile_cache

    conv_dispatch.set_conv_algorithm(conv)
    compile_cache.enable()
    return {"jax_backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind),
            "jax": jax.__version__, "jax_conv_algorithm": conv,
            "jax_worker_env": {k: os.environ.get(k) for k in env_keys}}


def configure_torch(state: dict, threads: int | None, env_keys: list) -> dict:
    import torch

    if threads:
        torch.set_num_threads(threads)
    return {"torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "torch_worker_env": {k: os.environ.get(k) for k in env_keys}}


def matmul_peak(state: dict, dtype: str) -> float:
    return tr.matmul_peak(dtype)


def torch_matmul_peak(state: dict, dtype: str, cuda: bool) -> float:
    return tr.torch_matmul_peak(dtype, cuda)


def _save_leaves(tree: dict, folder: Path) -> None:
    """Each leaf of a nested param dict as ``folder/<key path>.npy`` (float32)."""
    for key, value in traverse_util.flatten_dict(tree, sep="/").items():
        path = folder / f"{key}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, np.asarray(value, np.float32))


def _load_leaves(folder: Path, place=lambda a: a) -> dict:
    """The nested dict that ``_save_leaves`` wrote to ``folder``, each leaf passed through ``place``
    (e.g. to the device) as it is read."""
    flat = {path.relative_to(folder).with_suffix("").as_posix(): place(np.load(path)) for path in folder.rglob("*.npy")}
    return traverse_util.unflatten_dict(flat, sep="/")


def build_torch(state: dict, unet: str, seed: int, folder: str | None, cuda: bool):
    """The torch reference (kept here) and its SSDConfig; its Flax params go to ``folder``
    (``None``: kept in ``state`` for a JAX runner in this same process)."""
    from convert.reference_pair import reference_pair

    ref, params, config = reference_pair(*tr.model_configs(unet), seed)
    state["ref"] = ref.cuda() if cuda else ref
    if folder is None:
        state["flax_params"] = params
    else:
        _save_leaves(params, Path(folder))
    del params
    gc.collect()
    return config


def torch_reference(state: dict, unet: str, seed: int, cuda: bool) -> None:
    """The torch reference alone (the weights ``build_torch`` gives for the same seed), kept here."""
    from convert.reference_pair import reference_torch

    ref, _ = reference_torch(*tr.model_configs(unet), seed)
    state["ref"] = ref.cuda() if cuda else ref


def load_jax(state: dict, folder: str | None, config) -> None:
    """The params on the device, from ``state`` or one ``.npy`` at a time from ``folder`` (each
    host copy is freed before the next is read: the full model's host copies, ~4 GB, are never in
    memory at once next to the device's)."""
    import jax

    if folder is None:
        params = jax.device_put(state.pop("flax_params"))
    else:
        params = _load_leaves(Path(folder), lambda a: jax.block_until_ready(jax.device_put(a)))
    state["params"] = jax.block_until_ready(params)
    state["config"] = config
    del params
    gc.collect()


def drop_torch_reference(state: dict) -> None:
    """The torch model out of this process (``--no-torch --one-process``: JAX runs alone)."""
    state.pop("ref", None)
    gc.collect()


def drop_models(state: dict) -> None:
    for key in ("ref", "params", "flax_params", "runners"):
        state.pop(key, None)
    gc.collect()


def _add(state: dict, runner: tr.Runner) -> str:
    state.setdefault("runners", {})[runner.name] = runner
    return runner.name


def jax_forward(state: dict, dtype: str, b: int, h: int, w: int) -> tuple[str, dict]:
    runner, info = tr.jax_forward(state["params"], state["config"], dtype, b, h, w)
    return _add(state, runner), info


def torch_forward(state: dict, dtype: str, b: int, h: int, w: int, layout: str) -> tuple[str, None]:
    return _add(state, tr.torch_forward(state["ref"], dtype, b, h, w, layout)), None


def jax_marigold_dc(state: dict, dtype: str, h: int, w: int, steps: int) -> tuple[str, dict]:
    runner, info = tr.jax_marigold_dc(state["params"], state["config"], dtype, h, w, steps)
    return _add(state, runner), info


def torch_marigold_dc(state: dict, dtype: str, h: int, w: int, layout: str, steps: int) -> tuple[str, None]:
    return _add(state, tr.torch_marigold_dc(state["ref"], dtype, h, w, layout, steps)), None


def jax_train(state: dict, dtype: str, remat: bool, b: int, h: int, w: int, keep_params: bool = True) -> tuple[str, dict]:
    """``keep_params=False``: the train step takes over the loaded params (donated; no copy in memory)."""
    params = state["params"] if keep_params else state.pop("params")
    runner, info = tr.jax_train(params, state["config"], dtype, remat, tr.train_batch(b, h, w), keep_params)
    del params
    return _add(state, runner), info


def torch_train(state: dict, dtype: str, remat: bool, b: int, h: int, w: int, layout: str) -> tuple[str, None]:
    return _add(state, tr.torch_train(state["ref"], dtype, remat, tr.train_batch(b, h, w), layout)), None


def once(state: dict, name: str, cpu: bool) -> tuple[float, int | None, dict]:
    return state["runners"][name].once(cpu, record=False)


def drop_runners(state: dict) -> None:
    state.pop("runners", None)
    gc.collect()


COMMANDS = {f.__name__: f for f in (configure_jax, configure_torch, matmul_peak, torch_matmul_peak, build_torch,
                                    torch_reference, load_jax, drop_torch_reference, drop_models,
                                    jax_forward, torch_forward, jax_marigold_dc, torch_marigold_dc, jax_train,
                                    torch_train, once, drop_runners)}


# ------------------------------------------------------------------------------------------ hosts


def serve(conn) -> None:
    """A worker's loop: ``(command, args)`` in, ``("ok", value)`` or ``("error", traceback)`` out,
    until ``None``."""
    state: dict = {}
    while (msg := conn.recv()) is not None:
        command, args = msg
        try:
            conn.send(("ok", COMMANDS[command](state, *args)))
        except Exception:  # noqa: BLE001 - reported to the orchestrator, which raises it
            conn.send(("error", traceback.format_exc()))
    conn.close()


@contextlib.contextmanager
def _environment(env: dict):
    """``os.environ`` with ``env`` on top, for the duration (a spawned child inherits it at exec
    time, as variables read once at start-up such as ``GLIBC_TUNABLES`` need)."""
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Worker:
    """A spawned process (no state shared with this one) that runs ``COMMANDS`` on request;
    ``env`` is added to its environment from its start."""

    def __init__(self, name: str, env: dict | None = None):
        ctx = multiprocessing.get_context("spawn")
        self.name = name
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=serve, args=(child,), name=f"speed.timing {name}", daemon=True)
        with _environment(env or {}):
            self._proc.start()
        child.close()

    def request(self, command: str, *args):
        try:
            self._conn.send((command, args))
            status, value = self._conn.recv()
        except (EOFError, BrokenPipeError, ConnectionResetError):
            self._proc.join(5)
            raise WorkerError(f"the {self.name} worker died during {command!r} (exit code {self._proc.exitcode}; "
                              "-9 is usually the kernel's out-of-memory kill)") from None
        if status == "error":
            raise WorkerError(f"the {self.name} worker's {command!r} failed:\n{value}")
        return value

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(30)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()
        self._conn.close()


class LocalWorker:
    """The same commands run in this process (both frameworks share it: ``--one-process``)."""

    name = "local"

    def __init__(self):
        self.state: dict = {}

    def request(self, command: str, *args):
        return COMMANDS[command](self.state, *args)

    def close(self) -> None:
        drop_models(self.state)


@dataclasses.dataclass
class RemoteRunner(tr.Runner):
    """The orchestrator's handle on a runner that lives in ``worker``: keeps its times."""

    worker: object = None

    def once(self, cpu: bool, record: bool = True) -> tuple[float, int | None, dict]:
        dt, mem, counters = self.worker.request("once", self.name, cpu)
        if record:
            self.record(dt, mem, counters)
        return dt, mem, counters
