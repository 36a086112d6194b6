"""The single step as a serialised artefact (``jax.export``), for services without ssd-jax's model code.

    python -m ssd_jax.export --checkpoint CKPT --out DIR --size WxH [--platforms cpu,cuda,tpu]
        [--dtype float32|bfloat16] [--processing-resolution N] [--force]

``DIR`` holds ``forward.jaxexport`` (the serialised StableHLO of the whole path: uint8 to [-1, 1],
the resize to the processing size with Marigold's antialias, the edge padding, the sparse points
moved onto the processing grid, E, the UNet's step, D_C, the crop, the resize back to the input
size and the least-squares fit), ``weights.safetensors`` (float32, the forward's first argument,
in the order ``artefact.json`` lists) and ``artefact.json`` (the model's config, the sizes, the
platforms, the dtype, the ssd-jax and jax versions). The batch dimension is symbolic. Load it
with :func:`ssd_jax.serving.load`, which needs only jax and numpy.

jax.export lowers for platforms the machine does not have: an artefact for ``cuda`` or ``tpu``
can be written on a CPU-only machine (it runs there only if ``cpu`` is among its platforms).
Convolutions are ``lax.conv`` (``direct``) in an artefact for any platform but the CPU alone,
where the CPU's faster algorithms (``auto``) are traced in.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .runtime.cli_logging import setup_logging
from .serving import FORMAT, FORWARD_FILE, INFO_FILE, VERSION, WEIGHTS_FILE

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
MIN_POINTS = 2  # as the Pipeline: a scale and a shift need two points


class ExportError(ValueError):
    """A checkpoint or setting that cannot be exported; the message says why."""


def weight_names(params: Mapping) -> tuple[list[str], list[np.ndarray]]:
    """The params tree flattened in jax's leaf order: ``("group/module/.../kernel", ...)`` and the
    arrays (float32), the artefact's first argument."""
    import jax

    leaves = jax.tree_util.tree_leaves_with_path(params)
    names = ["/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path) for path, _ in leaves]
    if len(set(names)) != len(names):  # a key holding "/" would make two names one
        raise ExportError("the params' names are not unique once joined with '/'")
    return names, [np.asarray(a, np.float32) for _, a in leaves]


def grid_indices(hw: tuple[int, int], size: tuple[int, int], padded_size: tuple[int, int]) -> np.ndarray:
    """``[H * W]`` int32: the flat index on the padded processing grid of the cell holding each
    input pixel's centre (``ssd_jax.pipeline.sparse_to_grid``'s rule, :func:`~ssd_jax.pipeline.grid_cell`)."""
    from .pipeline import grid_cell

    h, w = hw
    py, px = grid_cell(np.arange(h), h, size[0]), grid_cell(np.arange(w), w, size[1])
    return (py[:, None] * padded_size[1] + px[None, :]).reshape(-1).astype(np.int32)


def build_forward(config, treedef, hw: tuple[int, int], resolution: int, dtype: str, conv_algorithm: str):
    """``forward(weights, images [B, H, W, 3] uint8, sparse [B, H, W] float32 metres) ->
    (depth [B, H, W] float32 metres, relative [B, H, W] in [-1, 1], degenerate [B] bool)``: the Pipeline's ``ssd`` path with its
    host steps (the image's scaling, NaN/inf/negative points as missing, the points onto the
    processing grid, nearest kept) in the graph; ``weights`` are the leaves of a params tree of
    ``treedef``. Returns it and the processing and padded sizes."""
    import jax
    import jax.numpy as jnp

    from .model import SSDModel
    from .pipeline import padded, processing_size, resize_and_pad

    model = SSDModel(config, jnp.dtype(dtype), conv_algorithm=conv_algorithm)
    if model.variant.pre_completes:
        raise ExportError(f"the {model.variant} variant completes C on the host (a Delaunay interpolation): "
                          "it has no exportable forward")
    size = processing_size(*hw, resolution)
    psize = (padded(size[0], model.latent_factor), padded(size[1], model.latent_factor))
    cells = jnp.asarray(grid_indices(hw, size, psize))
    unit = jnp.asarray(np.arange(256, dtype=np.float32) / 127.5 - 1.0)  # prepare_image's values, bit for bit

    def forward(weights, images, sparse):
        params = jax.tree_util.tree_unflatten(treedef, list(weights))
        rgb = resize_and_pad(unit[images], size, psize)
        sparse = sparse.astype(jnp.float32)
        valid = jnp.isfinite(sparse) & (sparse > 0)
        depth = jnp.where(valid, sparse, 0.0)
        b = images.shape[0]
        points = jnp.where(valid, depth, jnp.inf).reshape(b, -1)
        grid = jnp.full((b, psize[0] * psize[1]), jnp.inf, jnp.float32).at[:, cells].min(points)
        grid = grid.reshape(b, *psize)
        grid_valid = jnp.isfinite(grid)
        out, relative, degenerate = model.predict(params, rgb, jnp.where(grid_valid, grid, 0.0), grid_valid, depth, valid,
                                           crop=size)
        return out.astype(jnp.float32), relative.astype(jnp.float32), degenerate

    return forward, size, psize


def export(checkpoint: str | Path, hw: tuple[int, int], platforms: tuple[str, ...] = ("cpu",), dtype: str = "float32",
           processing_resolution: int | None = None):
    """Trace and lower the forward of ``checkpoint`` for inputs of ``hw`` (H, W) pixels and any
    batch size: ``(serialised bytes, weights {name: float32 array}, info dict)``."""
    import jax
    from jax import export as jax_export

    from . import __version__
    from .checkpoint import read_checkpoint, recorded_resolution
    from .pipeline import DEFAULT_PROCESSING_RESOLUTION

    params, config, meta = read_checkpoint(checkpoint)
    if processing_resolution is None:
        processing_resolution = recorded_resolution(meta, checkpoint) or DEFAULT_PROCESSING_RESOLUTION
    # "auto" rewrites convolutions only when tracing on a CPU (ssd_jax.ops.conv_dispatch): recorded as traced
    conv_algorithm = "auto" if tuple(platforms) == ("cpu",) and jax.default_backend() == "cpu" else "direct"
    names, arrays = weight_names(params)
    forward, size, psize = build_forward(config, jax.tree_util.tree_structure(params), hw, processing_resolution, dtype,
                                         conv_algorithm)
    (b,) = jax_export.symbolic_shape("b")
    specs = ([jax.ShapeDtypeStruct(a.shape, np.float32) for a in arrays],
             jax.ShapeDtypeStruct((b, *hw, 3), np.uint8), jax.ShapeDtypeStruct((b, *hw), np.float32))
    exported = jax_export.export(jax.jit(forward), platforms=tuple(platforms))(*specs)
    info = {
        "format": FORMAT, "version": VERSION, "method": "ssd",
        "ssd_jax_version": __version__, "jax_version": jax.__version__,
        "calling_convention_version": exported.calling_convention_version,
        "platforms": list(exported.platforms),
        "input_size": {"height": hw[0], "width": hw[1]},
        "processing_resolution": processing_resolution,
        "processing_size": {"height": size[0], "width": size[1]},
        "padded_size": {"height": psize[0], "width": psize[1]},
        "dtype": dtype, "conv_algorithm": conv_algorithm, "min_points": MIN_POINTS,
        "inputs": [{"name": "weights", "count": len(names), "file": WEIGHTS_FILE},
                   {"name": "images", "shape": ["B", hw[0], hw[1], 3], "dtype": "uint8"},
                   {"name": "sparse", "shape": ["B", hw[0], hw[1]], "dtype": "float32", "unit": "metres, 0 = missing"}],
        "outputs": [{"name": "depth", "shape": ["B", hw[0], hw[1]], "dtype": "float32", "unit": "metres"},
                    {"name": "relative", "shape": ["B", hw[0], hw[1]], "dtype": "float32", "unit": "[-1, 1], before the fit"},
                    {"name": "degenerate", "shape": ["B"], "dtype": "bool"}],
        "weights": names,
        "config": config.to_dict(),
    }
    return exported.serialize(), dict(zip(names, arrays)), info


def write(out: Path, serialised: bytes, weights: Mapping[str, np.ndarray], info: Mapping) -> Path:
    """The three files into ``out`` through a hidden sibling folder, published whole: a kill leaves
    no half artefact; an existing ``out`` keeps the files that are not the artefact's."""
    from safetensors.numpy import save_file

    from .runtime.folders import publish_folder, recover, staging_path

    out = Path(out).resolve()
    recover(out)
    stage = staging_path(out)
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    try:
        (stage / FORWARD_FILE).write_bytes(serialised)
        save_file(dict(weights), str(stage / WEIGHTS_FILE))
        (stage / INFO_FILE).write_text(json.dumps(info, indent=2))
        return publish_folder(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def listing(out: Path) -> str:
    """What ``out`` holds, a line per file with its size, and the artefact's platforms and sizes."""
    info = json.loads((out / INFO_FILE).read_text())
    lines = [f"{out}:"]
    for name in (FORWARD_FILE, WEIGHTS_FILE, INFO_FILE):
        lines.append(f"  {name:<22} {os.path.getsize(out / name) / 2**20:9.1f} MiB")
    size, proc = info["input_size"], info["processing_size"]
    lines.append(f"  platforms {', '.join(info['platforms'])}; input {size['width']}x{size['height']}, any batch; "
                 f"processed at {proc['width']}x{proc['height']}; {info['dtype']}; jax {info['jax_version']}, "
                 f"ssd-jax {info['ssd_jax_version']}")
    return "\n".join(lines)


def _platforms(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(p.strip().lower() for p in text.split(",") if p.strip()))
    bad = [p for p in names if p not in PLATFORMS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"platforms must be a comma-separated list of {', '.join(PLATFORMS)}; got {text!r}")
    return names


def build_parser() -> argparse.ArgumentParser:
    from .sizes import size_arg

    p = argparse.ArgumentParser(prog="python -m ssd_jax.export", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="an ssd-jax inference checkpoint (python -m convert)")
    p.add_argument("--out", required=True, type=Path, help="the artefact's folder")
    p.add_argument("--size", required=True, type=size_arg(), metavar="WxH", help="the input images' size, pixels")
    p.add_argument("--platforms", type=_platforms, default=("cpu",),
                   help=f"comma-separated, of {', '.join(PLATFORMS)} (default: cpu); lowered here, run where they are")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="compute dtype; weights stay float32 (default: %(default)s)")
    p.add_argument("--processing-resolution", type=int,
                   help="longer side the network sees, pixels (0 = the input size); default: the checkpoint's "
                        "recorded one, else 768 (Marigold's)")
    p.add_argument("--force", action="store_true", help="replace the artefact's files in an existing --out")
    p.add_argument("--verbose", action="store_true", help="third-party INFO logs (JAX, Orbax)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, "%(levelname)s: %(message)s")
    if args.processing_resolution is not None and args.processing_resolution < 0:
        print(f"error: --processing-resolution must be >= 0 (0 = the input size), got {args.processing_resolution}",
              file=sys.stderr)
        return 2
    out, ckpt = args.out.resolve(), args.checkpoint.resolve()
    if out == ckpt or ckpt in out.parents or out in ckpt.parents:
        print(f"error: --out {args.out} overlaps the checkpoint {args.checkpoint}; choose another folder", file=sys.stderr)
        return 2
    from .checkpoint import CheckpointError
    from .configs import ConfigError
    from .runtime import compile_cache
    from .runtime.errors import os_error_line

    try:
        if out.exists() and not out.is_dir():
            print(f"error: --out {args.out} is a file; give a folder", file=sys.stderr)
            return 2
        if out.exists() and any(out.iterdir()) and not args.force:
            print(f"error: {args.out} exists and is not empty; pass --force to replace the artefact's files in it",
                  file=sys.stderr)
            return 2
    except OSError as e:  # a folder that cannot be searched or listed
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2

    compile_cache.enable()
    try:
        serialised, weights, info = export(args.checkpoint, args.size, args.platforms, args.dtype,
                                           args.processing_resolution)
    except (CheckpointError, ConfigError, ExportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        write(out, serialised, weights, info)
    except OSError as e:
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 1
    print(listing(out))
    if set(info["platforms"]) - {"cpu"}:
        print("note: lowered for " + ", ".join(p for p in info["platforms"] if p != "cpu")
              + " on this machine; it runs there, and only cpu can run here")
    return 0


if __name__ == "__main__":
    sys.exit(main())
