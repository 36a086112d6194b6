"""A local web demo of depth completion: an image and its sparse depth in, the dense metric depth out.

    python -m ssd_jax.demo --checkpoint CKPT [--port 7860] [--host 127.0.0.1] [--processing-resolution N]
        [--dtype float32|bfloat16]

The page takes an image and its sparse ``.npy`` (``[H, W]`` float metres, 0 = missing) as uploads,
or the shipped sample (``samples/room``), or a dense GT ``.npy`` from which N points are sampled
(seeded, uniformly among its GT > 0 pixels); a method (``ssd``, ``e2e-ls`` where the checkpoint
runs it, and ``interpolation``, the barycentric baseline); and shows the depth with a colour bar in
metres and the points, the time, MAE and RMSE against a GT, and the depth ``.npy`` (float32
``[H, W]`` metres) to download. Bad input is the CLI's named one-line error, in the page.

It is built on Gradio (the ``demo`` extra: ``pip install -e ".[demo]"``), which only
:func:`build_app` and the command line import: ``ssd_jax`` and this module's logic load without it.
Nothing reaches the internet: no share link, no analytics, the theme's fonts served by the demo
itself. The logic (:class:`Demo`: the pipelines, one run, the GT sampling, the files written) is
plain Python; :func:`build_app` lays out the page.
"""

from __future__ import annotations

import argparse
import dataclasses
import html
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .checkpoint import CheckpointError, read_checkpoint, recorded_resolution
from .configs import ConfigError
from .depth.interpolation import DegeneratePoints, barycentric_interpolate
from .depth.metrics import mae_rmse
from .depth.visualize import save_depth_png
from .pipeline import DEFAULT_PROCESSING_RESOLUTION, Pipeline, prepare_image, prepare_sparse
from .runtime.errors import InputError, os_error_line
from .runtime.reading import read_npy, read_rgb
from .sizes import format_size

log = logging.getLogger(__name__)

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "room"  # image.png, sparse.npy, gt.npy (a source checkout)
NETWORK_METHODS = ("ssd", "e2e-ls")  # the single-step methods the page offers, where the checkpoint runs them
INTERPOLATION = "interpolation"
TITLES = {"ssd": "Marigold-SSD", "e2e-ls": "Marigold-E2E + LS", INTERPOLATION: "barycentric interpolation"}
FROM_FILE, FROM_GT = "the sparse .npy", "N points sampled from the GT"
INSTALL = "pip install -e '.[demo]'"
DEFAULT_POINTS = 100
CSS = "#image-preview img, #depth-output img { image-rendering: pixelated; } .demo-error { color: #b91c1c; }"


def _named(e: Exception, path: str | Path) -> InputError:
    """``e``'s message prefixed with the file's name, as the CLI prefixes the path; an upload's
    temporary path inside the message is shown as the name the user gave it."""
    name = Path(path).name
    return InputError(f"{name}: {str(e).replace(str(path), name)}")


def read_gt(path: str | Path, hw: tuple[int, int]) -> np.ndarray:
    """A dense GT ``.npy`` on the image's ``(H, W)`` grid -> float64 metres, non-finite set to 0
    (missing); else ``InputError`` named as ``ssd_jax.infer --gt`` names it."""
    gt = read_npy(path, InputError, "GT")
    if gt.shape != tuple(hw) or not np.issubdtype(gt.dtype, np.number):
        raise InputError(f"GT {path} is {gt.dtype} {list(gt.shape)}, not numbers [H, W] on the image's grid {list(hw)}")
    gt = np.where(np.isfinite(gt), gt, 0.0).astype(np.float64)
    if not (gt > 0).any():
        raise InputError(f"GT {path} has no valid (> 0) pixel")
    return gt


def sample_points(gt: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points drawn uniformly without replacement among the ``gt > 0`` (finite) pixels, with
    ``seed``: ``[H, W]`` float32 metres, the GT's value there, 0 elsewhere."""
    gt = np.asarray(gt, np.float64)
    valid = np.flatnonzero(np.isfinite(gt) & (gt > 0))
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise InputError(f"the number of points must be an integer >= 0, got {n!r}")
    if n > len(valid):
        raise InputError(f"GT has {len(valid)} valid (> 0) pixel(s): {int(n)} points cannot be sampled from it")
    chosen = np.random.default_rng(int(seed)).choice(valid, size=int(n), replace=False)
    out = np.zeros(gt.size, np.float32)
    out[chosen] = gt.flat[chosen]
    return out.reshape(gt.shape)


def write_depth(path: Path, depth: np.ndarray) -> Path:
    """``depth`` as float32 ``[H, W]`` metres in ``path`` (a ``.npy``), whole or not at all."""
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with open(tmp, "wb") as f:  # a file object: np.save would append .npy to the name
            np.save(f, np.asarray(depth, np.float32), allow_pickle=False)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


@dataclasses.dataclass
class Result:
    """One run: what the page shows and offers."""

    depth: np.ndarray  # [H, W] float32 metres (interpolation: 0 outside the points' hull)
    sparse: np.ndarray  # [H, W] float32 metres, the points used, 0 = missing
    npy: Path  # the depth, float32 [H, W] metres
    picture: Path  # the depth with a colour bar in metres and the points
    seconds: float  # the method's call alone
    compiled: bool  # whether that call compiled the forward (its time includes that)
    lines: list[str]  # the summary: time, depth and points, the method, MAE/RMSE
    warnings: list[str]  # what the pipeline warned about (treated-as-missing points, a negative fit...)

    def html(self) -> str:
        return "".join(f"<p>{html.escape(line)}</p>" for line in self.lines + [f"warning: {w}" for w in self.warnings])


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


class Demo:
    """The pipelines of the methods the checkpoint runs, sharing one copy of the params, and the
    folder the demo writes its results to (``out_dir``, its own)."""

    def __init__(self, pipelines: Mapping[str, Pipeline], out_dir: str | Path, checkpoint: str | Path = ""):
        self.pipelines = dict(pipelines)
        self.out_dir = Path(out_dir)
        self.checkpoint = Path(checkpoint) if checkpoint else None
        self._runs = 0

    @classmethod
    def from_checkpoint(cls, path: str | Path, out_dir: str | Path, processing_resolution: int | None = None,
                        dtype: Any = "float32") -> Demo:
        """Every method of :data:`NETWORK_METHODS` the checkpoint runs, decided as
        ``Pipeline.from_checkpoint`` decides (``Method.check_checkpoint``), the checkpoint read once.
        ``ssd`` runs from any; a checkpoint it cannot read raises ``CheckpointError``, as
        ``ssd_jax.infer`` names it."""
        import jax
        import jax.numpy as jnp

        from . import methods

        params, config, meta = read_checkpoint(path)
        if processing_resolution is None:
            processing_resolution = recorded_resolution(meta, path) or DEFAULT_PROCESSING_RESOLUTION
        shared = None  # on the device once, for every pipeline
        pipelines = {}
        for name in NETWORK_METHODS:
            try:
                methods.get(name).check_checkpoint(path, params, config, meta)
            except CheckpointError as e:
                if name == "ssd":
                    raise
                log.info("%s is not offered: %s", name, e)
                continue
            if shared is None:
                shared = jax.device_put(jax.tree_util.tree_map(jnp.asarray, dict(params)))
            pipelines[name] = Pipeline(shared, config, dtype, processing_resolution, name)
        return cls(pipelines, out_dir, path)

    @property
    def methods(self) -> list[str]:
        """What the page offers: the network methods the checkpoint runs, then ``interpolation``."""
        return [*self.pipelines, INTERPOLATION]

    @property
    def processing_resolution(self) -> int:
        return next(iter(self.pipelines.values())).processing_resolution

    def inputs(self, image: str | Path | None, sparse: str | Path | None = None, gt: str | Path | None = None,
               points: int | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, str]:
        """The files as read and checked: ``(rgb [H, W, 3] uint8, sparse [H, W] float32 metres,
        gt [H, W] metres or None, where the points came from)``. ``points``: sample that many from
        ``gt`` instead of reading ``sparse``. A bad file: ``InputError`` with the CLI's message,
        prefixed with the file's name."""
        if image is None:
            raise InputError("no image: upload one (.png or .jpg) or use the shipped sample")
        try:
            rgb = read_rgb(image, InputError, "image file")
            hw = prepare_image(rgb).shape[:2]
        except InputError as e:
            raise _named(e, image) from None
        gt_map = None
        if gt is not None:
            try:
                gt_map = read_gt(gt, hw)
            except InputError as e:
                raise _named(e, gt) from None
        if points is not None:
            if gt_map is None:
                raise InputError(f"no GT: upload a dense GT .npy to sample {points} points from (or use the sparse .npy)")
            source, what = gt, f"{points} points sampled from {Path(gt).name} (seed {seed})"
            try:
                chosen = sample_points(gt_map, points, seed)
                depth, _ = prepare_sparse(chosen, hw)
            except InputError as e:
                raise _named(e, source) from None
        else:
            if sparse is None:
                raise InputError("no sparse depth: upload its .npy ([H, W] metres, 0 = missing), or sample points from a GT")
            try:
                depth, valid = prepare_sparse(sparse, hw)
            except InputError as e:
                raise _named(e, sparse) from None
            what = f"{int(valid.sum())} points from {Path(sparse).name}"
        return rgb, depth, gt_map, what

    def run(self, image: str | Path | None, sparse: str | Path | None = None, gt: str | Path | None = None,
            method: str = "ssd", points: int | None = None, seed: int = 0) -> Result:
        """One sample through ``method``; the depth ``.npy`` and its picture written to a new folder
        of ``out_dir``. Bad input raises ``InputError`` (see :meth:`inputs`); nothing is written."""
        if method not in self.methods:
            raise InputError(f"method must be one of {', '.join(self.methods)}, got {method!r}")
        collect = _Collect()
        own = logging.getLogger("ssd_jax")
        own.addHandler(collect)
        try:
            rgb, depth_in, gt_map, what = self.inputs(image, sparse, gt, points, seed)
            t0 = time.perf_counter()
            if method == INTERPOLATION:  # at the input size, as eval.run's baseline: 0 outside the hull
                try:
                    depth = barycentric_interpolate(depth_in, strict=True)
                except DegeneratePoints as e:
                    raise _named(InputError(str(e)), sparse if points is None else gt) from None
                compiled = False
            else:
                pipe = self.pipelines[method]
                try:
                    depth = pipe(rgb, depth_in)
                except InputError as e:
                    raise _named(e, image) from None
                compiled = pipe.last_call_compiled
            seconds = time.perf_counter() - t0
        finally:
            own.removeHandler(collect)
        bad = int((~np.isfinite(depth)).sum())
        if bad:
            raise InputError(f"{Path(image).name}: the prediction has {bad} non-finite pixel(s); nothing written")
        self._runs += 1
        folder = Path(tempfile.mkdtemp(prefix=f"{self._runs:04d}-", dir=self.out_dir))
        stem = Path(image).stem
        npy = write_depth(folder / f"{stem}_depth.npy", depth)
        shown = np.where(depth > 0, depth, np.nan) if method == INTERPOLATION else depth
        picture = folder / f"{stem}_depth.png"
        save_depth_png(picture, shown, points=depth_in)
        h, w = depth.shape
        timing = f"time {seconds:.2f} s" + (", including compilation" if compiled else "")
        lines = [timing,
                 f"{TITLES[method]} ({method}) on {Path(image).name}, {format_size((h, w))}, {what}: "
                 f"depth {depth.min():.3f}..{depth.max():.3f} m"
                 + (" (0 outside the points' hull)" if method == INTERPOLATION else "")]
        if gt_map is not None:
            mae, rmse, _ = mae_rmse(depth, gt_map)
            lines.append(f"against GT {Path(gt).name} ({gt_map[gt_map > 0].min():.2f}..{gt_map.max():.2f} m): "
                         f"MAE {mae:.3f} m, RMSE {rmse:.3f} m")
        return Result(depth, depth_in, npy, picture, seconds, compiled, lines, collect.messages)


# --------------------------------------------------------------------------------------------
# The page (Gradio) and the command line.


def _error_html(message: str) -> str:
    return f'<p class="demo-error"><b>error:</b> {html.escape(message)}</p>'


def build_app(demo: Demo):
    """The page: inputs on the left, the result on the right. Returns a ``gradio.Blocks``."""
    import gradio as gr

    sample = SAMPLE if all((SAMPLE / f).is_file() for f in ("image.png", "sparse.npy", "gt.npy")) else None

    def use_sample():
        return str(sample / "image.png"), str(sample / "sparse.npy"), str(sample / "gt.npy"), FROM_FILE

    def preview(image):
        try:
            return read_rgb(image) if image else None
        except ValueError:  # named by the run
            return None

    def run(image, sparse, gt, source, points, seed, method):
        try:
            r = demo.run(image, sparse, gt, method, int(points) if source == FROM_GT else None, int(seed or 0))
        except InputError as e:
            return None, "", None, _error_html(str(e))
        except OSError as e:  # the results folder: a full disk, removed under the demo
            return None, "", None, _error_html(f"could not write the result: {os_error_line(e)}")
        except Exception as e:  # a bug: one line in the page, the traceback in the demo's log
            log.exception("the run failed")
            return None, "", None, _error_html(f"the run failed ({type(e).__name__}: {e}); the demo's log has the details")
        return str(r.picture), r.html(), str(r.npy), ""

    with gr.Blocks(title="ssd-jax: depth completion") as app:
        gr.Markdown("## ssd-jax: dense metric depth from an image and sparse depth\n"
                    f"Checkpoint `{demo.checkpoint}`, processing resolution "
                    f"{demo.processing_resolution or 'native'}. Sparse and GT depth: `.npy`, `[H, W]` float metres "
                    "on the image's grid, 0 where missing.")
        with gr.Row():
            with gr.Column():
                with gr.Row():
                    image = gr.File(label="image (.png, .jpg)", elem_id="image-input", scale=2)
                    shown = gr.Image(label="image", interactive=False, elem_id="image-preview", height=160, scale=1,
                                     buttons=[])
                sparse = gr.File(label="sparse depth (.npy)", elem_id="sparse-input")
                gt = gr.File(label="dense GT (.npy, optional: MAE and RMSE, or points sampled from it)", elem_id="gt-input")
                source = gr.Radio([FROM_FILE, FROM_GT], value=FROM_FILE, label="sparse points from", elem_id="source")
                with gr.Row():
                    points = gr.Slider(2, 10_000, value=DEFAULT_POINTS, step=1, label="N points sampled from the GT",
                                       elem_id="points")
                    seed = gr.Number(0, precision=0, minimum=0, label="seed", elem_id="seed")
                method = gr.Radio(demo.methods, value=demo.methods[0], label="method", elem_id="method")
                with gr.Row():
                    sample_button = gr.Button("use the shipped sample", elem_id="sample-button", visible=sample is not None)
                    run_button = gr.Button("run", variant="primary", elem_id="run-button")
            with gr.Column():
                error = gr.HTML("", elem_id="error-text")
                picture = gr.Image(label="depth [m], with the sparse points", type="filepath", format="png",
                                   interactive=False, elem_id="depth-output")
                summary = gr.HTML("", elem_id="result-text")
                npy = gr.File(label="depth .npy (float32 [H, W] metres)", interactive=False, elem_id="depth-download")
        if sample is not None:
            sample_button.click(use_sample, outputs=[image, sparse, gt, source])
        image.change(preview, inputs=image, outputs=shown)
        run_button.click(run, inputs=[image, sparse, gt, source, points, seed, method],
                         outputs=[picture, summary, npy, error], concurrency_limit=1)
    return app


def _gradio_missing() -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec("gradio") is None
    except ValueError:  # sys.modules["gradio"] is None: imports of it are refused
        return True


def port_problem(host: str, port: int) -> str | None:
    """Why the page cannot be served on ``host:port`` (the port taken, the address not this
    machine's), or None."""
    import socket

    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: a closed port's TIME_WAIT is free
            s.bind(infos[0][4])
    except OSError as e:
        return f"cannot serve on {host}:{port}: {e.strerror or e} (choose another --port or --host)"
    return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ssd_jax.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="an ssd-jax inference checkpoint (python -m convert, "
                                                                  "or train.run's export)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default: %(default)s, this machine only)")
    p.add_argument("--port", type=int, default=7860, help="port (default: %(default)s)")
    p.add_argument("--processing-resolution", type=int,
                   help="longer side the network sees, pixels (0 = native); default: the one the checkpoint was "
                        "trained at when it records one (train.run's demo: 64), else 768 (Marigold's)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="compute dtype; params stay float32 (default: %(default)s; bfloat16 belongs to GPUs)")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Gradio, Orbax, JAX)")
    return p


def main(argv=None, *, restart_for_cpu: bool = False) -> int:
    """Serve the page until interrupted (Ctrl-C, SIGTERM); the results folder is removed at exit.
    ``restart_for_cpu``: the command-line entry point's (``cpu_process``), once the command line is checked."""
    args = build_parser().parse_args(argv)
    from .runtime.cli_logging import setup_logging

    setup_logging(args.verbose, "%(levelname)s: %(message)s")
    if args.processing_resolution is not None and args.processing_resolution < 0:
        print(f"error: --processing-resolution must be >= 0 (0 = native), got {args.processing_resolution}", file=sys.stderr)
        return 2
    if not 0 < args.port < 65536:
        print(f"error: --port must be in 1..65535, got {args.port}", file=sys.stderr)
        return 2
    if _gradio_missing():
        print(f"error: the demo needs gradio: {INSTALL}", file=sys.stderr)
        return 2
    taken = port_problem(args.host, args.port)  # before the checkpoint loads: seconds, not a minute
    if taken:
        print(f"error: {taken}", file=sys.stderr)
        return 2
    if restart_for_cpu:
        from .runtime import cpu_process

        cpu_process.reexec_with_cpu_settings(differentiates=False, verbose=args.verbose)
    from .runtime import compile_cache

    compile_cache.enable()
    os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"  # before gradio is imported: no telemetry, no version check
    out_dir = Path(tempfile.mkdtemp(prefix="ssd-jax-demo-"))
    try:
        return _serve(args, out_dir)
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)


def _serve(args, out_dir: Path) -> int:
    """Load the checkpoint, then serve the page until Ctrl-C or SIGTERM; results go to ``out_dir``."""
    os.environ.setdefault("GRADIO_TEMP_DIR", str(out_dir / "gradio"))  # the uploads and Gradio's copies, removed with it
    try:
        demo = Demo.from_checkpoint(args.checkpoint, out_dir, args.processing_resolution, args.dtype)
    except (CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        import gradio as gr
    except ImportError as e:  # found but broken
        print(f"error: the demo needs gradio, which does not import ({e}): {INSTALL}", file=sys.stderr)
        return 2
    if not args.verbose:
        for name in ("httpx", "gradio", "uvicorn"):
            logging.getLogger(name).setLevel(logging.WARNING)
    app = build_app(demo)
    stopped = threading.Event()
    signal.signal(signal.SIGTERM, lambda signum, frame: stopped.set())
    theme = gr.themes.Default()  # its fonts ship with Gradio: nothing from Google Fonts
    try:
        app.launch(server_name=args.host, server_port=args.port, share=False, quiet=True, prevent_thread_lock=True,
                   theme=theme, css=CSS, ssr_mode=False, mcp_server=False, show_error=False,
                   allowed_paths=[str(SAMPLE)] if SAMPLE.is_dir() else None)
    except OSError as e:  # taken since it was checked
        print(f"error: cannot serve on {args.host}:{args.port}: {str(e).split('. ')[0]}", file=sys.stderr)
        return 2
    host = "127.0.0.1" if args.host in ("0.0.0.0", "") else args.host
    print(f"ssd-jax demo: {', '.join(demo.methods)} from {args.checkpoint}; results in {out_dir} (removed at exit); "
          f"open http://{host}:{args.port}", flush=True)
    try:
        while not stopped.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
    return 0

if __name__ == "__main__":
    sys.exit(main(restart_for_cpu=True))
