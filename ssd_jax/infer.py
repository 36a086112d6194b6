"""Dense metric depth from an RGB image and a sparse depth map.

    python -m ssd_jax.infer --checkpoint CKPT --image IMG.png --sparse SPARSE.npy --out DEPTH.npy
        [--gt GT.npy] [--processing-resolution N] [--vis DEPTH.png [--vis-range MIN,MAX] [--vis-points]]
        [--dtype float32|bfloat16]
        [--method ssd|e2e-ls|marigold-ls|marigold-optim|marigold-dc [--steps N] [--ensemble E] [--seed S]
         [--ensembling marigold|points]]

Folder mode: ``--image DIR --sparse DIR --out DIR [--vis DIR] [--batch-size N]`` pairs
``DIR/name.png`` (or .jpg) with ``SPARSE_DIR/name.npy`` and writes ``OUT/name.npy`` (and
``VIS/name.png``); a sample that fails is named and the rest go on (exit 1). ``--batch-size N``
runs up to N images of one size in one forward (``ssd``, ``e2e-ls``; the ``marigold-*`` methods run
one at a time), the images grouped by size; each line's time is then its batch's over its size.
An output that is an input is refused; an existing one needs ``--force`` (or, folder mode,
``--skip-existing`` to continue a run: a sample's missing outputs are written, an existing one is
never replaced). Outputs are written whole or not at all (a temporary file, renamed).
SPARSE is ``[H, W]`` float metres, 0 where missing; the output is float32 ``[H, W]`` metres at
the image's resolution. ``--gt`` (a file, or a folder of ``name.npy``, same format): also print
MAE and RMSE against it (metres, over GT > 0).
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import methods
from .runtime import cpu_process
from .runtime.cli_logging import setup_logging
from .runtime.errors import os_error_line

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class UsageError(Exception):
    """A command line that cannot run as given; the message says why."""


def _npy(path: Path) -> Path:
    """The file ``np.save`` writes for ``path`` (it appends ``.npy`` when missing)."""
    return path if path.suffix == ".npy" else path.with_name(path.name + ".npy")


def _pairs(image: Path, sparse: Path, out: Path, vis: Path | None) -> list[tuple[Path, Path, Path, Path | None]]:
    """(image, sparse, depth .npy, PNG or None) per sample; nothing is created or written."""
    if image.is_dir():
        if not sparse.is_dir():
            raise UsageError(f"--image is a folder, so --sparse must be one too ({sparse} is not)")
        if vis is not None and vis.exists() and not vis.is_dir():
            raise UsageError(f"--image is a folder, so --vis must be one too ({vis} is a file)")
        if out.exists() and not out.is_dir():
            raise UsageError(f"--image is a folder, so --out must be one too ({out} is a file)")
        images = sorted(p for p in image.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise UsageError(f"no .png/.jpg images in {image}")
        return [(p, sparse / f"{p.stem}.npy", out / f"{p.stem}.npy", vis / f"{p.stem}.png" if vis else None)
                for p in images]
    if not image.is_file():
        raise UsageError(f"image file {image} does not exist")
    if not sparse.is_file():
        raise UsageError(f"sparse depth file {sparse} does not exist")
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the .npy file to write (a folder --out needs a folder --image)")
    if vis is not None and vis.is_dir():
        raise UsageError(f"--vis {vis} is a folder; give the .png file to write")
    return [(image, sparse, _npy(out), vis)]


def _check_outputs(pairs, inputs: list[Path], force: bool, skip_existing: bool) -> list:
    """Refuse an output that is an input; an existing output needs ``--force`` (or, to continue
    a folder run, ``--skip-existing``: its samples are left out). Returns the samples to run."""
    protected = {p.resolve() for p in inputs}  # folders too: nothing is written inside an input
    for image, sparse, out, vis in pairs:
        protected.update({image.resolve(), sparse.resolve()})
    written: dict[Path, Path] = {}
    for image, _, *outputs in pairs:
        for o in outputs:
            if o is not None and o.resolve() in written:
                raise UsageError(f"{written[o.resolve()]} and {image} would both write {o}: rename one of them")
            if o is not None:
                written[o.resolve()] = image
    todo = []
    for sample in pairs:
        outputs = [o for o in sample[2:] if o is not None]
        for o in outputs:
            if o.resolve() in protected:
                raise UsageError(f"{o} is an input; it will not be overwritten (choose another --out/--vis)")
            holder = next((p for p in protected if p in o.resolve().parents), None)
            if holder is not None:
                raise UsageError(f"{o} lies inside the input {holder}; nothing is written inside an input "
                                 "(choose another --out/--vis)")
        existing = [o for o in outputs if o.exists()]
        if existing and skip_existing and all(o.exists() for o in outputs):
            continue
        if existing and not force and not skip_existing:  # --skip-existing writes a half-done sample's missing outputs
            raise UsageError(f"{existing[0]} exists; pass --force to replace it"
                             + (" or --skip-existing to continue a folder run" if len(pairs) > 1 else ""))
        todo.append(sample)
    return todo


def _write_npy(path: Path, array: np.ndarray) -> None:
    buffer = io.BytesIO()  # in memory first: numpy's short write on a full disk names no errno
    np.save(buffer, array, allow_pickle=False)
    path.write_bytes(buffer.getvalue())


def _save_atomic(path: Path, write) -> None:
    """Write through a temporary file in the same folder, renamed at the end: an interrupted
    write never leaves a truncated output, and an old output stays whole until then."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _metres_range(text: str) -> tuple[float, float]:
    """``"0.5,10"`` -> (0.5, 10.0) metres, MIN < MAX."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX in metres, e.g. 0.5,10; got {text!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"expected finite MIN < MAX, got {text!r}")
    return lo, hi


def _points(sparse: Path) -> np.ndarray:
    """The sparse map's valid points for the --vis overlay (the file was read and checked already)."""
    arr = np.asarray(np.load(sparse, allow_pickle=False), np.float64)
    return np.where(np.isfinite(arr) & (arr > 0), arr, 0.0)


def _gt_for(gt: Path | None, image: Path, folder_mode: bool) -> Path | None:
    return None if gt is None else (gt / f"{image.stem}.npy" if folder_mode else gt)


def _check_gt(gt_path: Path, hw: tuple[int, int]) -> np.ndarray:
    """The GT array, if it is numbers on the image's ``(H, W)`` grid; else InputError naming the file."""
    from .pipeline import InputError
    from .runtime.reading import read_npy

    gt = read_npy(gt_path, InputError, "GT")
    if gt.shape != tuple(hw) or not np.issubdtype(gt.dtype, np.number):
        raise InputError(f"GT {gt_path} is {gt.dtype} {list(gt.shape)}, not numbers [H, W] on the image's grid "
                         f"{list(hw)}")
    return gt


def _score(gt_path: Path, depth: np.ndarray) -> tuple[float, float, float, float]:
    """(MAE, RMSE, GT min, GT max) in metres over GT > 0; a bad GT file raises InputError naming it."""
    from .depth.metrics import mae_rmse
    from .pipeline import InputError

    gt = _check_gt(gt_path, depth.shape)
    gt = np.where(np.isfinite(gt), gt, 0.0).astype(np.float64)
    mae, rmse, n = mae_rmse(depth, gt)
    if n == 0:
        raise InputError(f"GT {gt_path} has no valid (> 0) pixel")
    return mae, rmse, float(gt[gt > 0].min()), float(gt.max())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ssd_jax.infer", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="an ssd-jax inference checkpoint (python -m convert)")
    p.add_argument("--image", required=True, type=Path, help="image file or folder")
    p.add_argument("--sparse", required=True, type=Path, help=".npy [H, W] metres (0 = missing), or folder")
    p.add_argument("--out", required=True, type=Path, help="output .npy, or folder")
    p.add_argument("--gt", type=Path, help="optional ground truth, .npy [H, W] metres (0 = missing), or folder: "
                                           "prints MAE and RMSE against it")
    p.add_argument("--processing-resolution", type=int,
                   help="longer side the network sees, pixels (0 = native); default: the one the checkpoint was "
                        "trained at when it records one (train.run's demo: 64), else 768 (Marigold's)")
    p.add_argument("--vis", type=Path, help="a picture of the depth with a colour bar in metres, .png (or folder)")
    p.add_argument("--vis-range", type=_metres_range, metavar="MIN,MAX",
                   help="--vis: a fixed colour range in metres, so that pictures compare (default: each picture's "
                        "2nd..98th percentile)")
    p.add_argument("--vis-points", action="store_true", help="--vis: overlay the sparse points")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="compute dtype; params stay float32 (default: %(default)s; bfloat16 belongs to GPUs)")
    p.add_argument("--method", choices=methods.names(), default="ssd",
                   help="; ".join(f"{name}: {methods.get(name).summary}" for name in methods.names())
                        + " (default: %(default)s; e2e-ls needs a freshly converted Marigold-E2E checkpoint, the "
                          "marigold-* methods a converted Marigold one)")
    p.add_argument("--steps", type=int, default=methods.DEFAULT_STEPS,
                   help="marigold-*: DDIM steps (default: %(default)s, the papers')")
    p.add_argument("--ensemble", type=int, default=1, help="marigold-*: ensemble members (default: %(default)s)")
    p.add_argument("--ensembling", choices=methods.ENSEMBLINGS,
                   help="marigold-ls/-optim: how members are combined: marigold (aligned to each other as Marigold "
                        "does, then one fit to the points; the default) or points (each fitted to the points, then "
                        "their median; marigold-dc's own)")
    p.add_argument("--seed", type=int, default=2024,
                   help="marigold-*: the seed of the members' initial noise (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=1, metavar="N",
                   help="folder mode: run up to N images of one size in one forward (ssd, e2e-ls; the marigold-* "
                        "methods run one at a time); the images are grouped by size, and each line's time is its "
                        "batch's over its size (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="replace existing outputs (never an input)")
    p.add_argument("--skip-existing", action="store_true",
                   help="folder mode: leave out the samples whose outputs exist (to continue a run)")
    p.add_argument("--verbose", action="store_true",
                   help="also name the CPU settings the tool restarts with, and third-party INFO logs (Orbax, JAX)")
    return p


def main(argv=None, *, restart_for_cpu: bool = False) -> int:
    """``restart_for_cpu``: the command-line entry point's (``cpu_process``), once the command line is checked."""
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose, "%(levelname)s: %(message)s")
    from .pipeline import InputError

    try:
        if args.processing_resolution is not None and args.processing_resolution < 0:
            raise UsageError(f"--processing-resolution must be >= 0 (0 = native), got {args.processing_resolution}")
        if args.batch_size < 1:
            raise UsageError(f"--batch-size must be >= 1, got {args.batch_size}")
        from .pipeline import Sampling

        try:
            sampling = Sampling(args.steps, args.ensemble, args.seed, args.ensembling).for_method(args.method)
        except InputError as e:
            raise UsageError(f"--{e}") from None
        pairs = _pairs(args.image, args.sparse, args.out, args.vis)
        if args.gt is not None and args.image.is_dir() != args.gt.is_dir():
            raise UsageError(f"--gt {args.gt} must be a {'folder' if args.image.is_dir() else 'file'}, as --image is")
        if (args.vis_range or args.vis_points) and args.vis is None:
            raise UsageError("--vis-range and --vis-points shape the --vis picture: give --vis too")
        inputs = [args.checkpoint, args.image, args.sparse, *([args.gt] if args.gt else [])]
        _check_outputs(pairs, inputs, args.force, args.skip_existing)  # before the lock: a refusal writes nothing
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if restart_for_cpu:  # after the checks: --help and a refused command line answer before any re-run
        cpu_process.reexec_with_cpu_settings(differentiates=methods.differentiates(args.method), verbose=args.verbose)
    from .runtime import compile_cache

    compile_cache.enable()
    from .runtime.locks import LockedError, exclusive

    target = args.out if args.image.is_dir() else pairs[0][2]  # the file written: --out x and x.npy are one
    try:
        with exclusive(target, "ssd_jax.infer"):
            if args.vis is not None and args.vis.resolve() != target.resolve():
                with exclusive(args.vis, "ssd_jax.infer"):
                    return _run(args, pairs, inputs, sampling)
            return _run(args, pairs, inputs, sampling)
    except LockedError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the lock's folder cannot be made or written
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2


def _image_size(path: Path) -> tuple[int, int] | None:
    """``(H, W)`` of an image upright (its EXIF orientation applied), from its header alone; None
    where it cannot be read (preparing the sample names why)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
            return (w, h) if im.getexif().get(0x0112) in (5, 6, 7, 8) else (h, w)  # turned a quarter
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return None


def _chunks(pipe, todo: list, size: int, failed: list[str]):
    """``(chunk, pad_to)`` to run: up to ``size`` prepared samples of one size each, as
    ``(sample, prepared, seconds to prepare)``. With ``size`` > 1 the samples are grouped by image
    size (in the order each size first appears) and prepared as their batch fills, so that only
    a batch is held; a size's last, smaller batch is padded to ``size`` when a full one ran (it
    reuses that forward rather than compiling its own). A sample that fails preparation is named
    in ``failed`` and the rest go on."""
    from .pipeline import InputError

    groups: dict = {}
    for sample in todo:
        groups.setdefault(_image_size(sample[0]) if size > 1 else None, []).append(sample)
    full = set()
    for group in groups.values():
        waiting: dict = {}
        for sample in group:
            t0 = time.perf_counter()
            try:
                prepared = pipe.prepare(sample[0], sample[1], label=sample[0].name if size > 1 else None)
            except InputError as e:
                print(f"error: {sample[0]}: {e}", file=sys.stderr)
                failed.append(sample[0].name)
                continue
            batch = waiting.setdefault(prepared.key, [])
            batch.append((sample, prepared, time.perf_counter() - t0))
            if len(batch) == size:
                full.add(prepared.key)
                yield waiting.pop(prepared.key), None
        for key, batch in waiting.items():
            yield batch, size if key in full else None


def _save_sample(args, sample, depth: np.ndarray, timing: str, failed: list[str], scores: list) -> bool:
    """Write one sample's outputs and print its line; False (its name in ``failed``) where it is not
    written: a non-finite prediction, an output another program wrote meanwhile, a failed write."""
    from .depth.visualize import save_depth_png
    from .pipeline import InputError

    image, sparse, out, vis = sample
    if not np.all(np.isfinite(depth)):
        print(f"error: {image}: the prediction has {int((~np.isfinite(depth)).sum())} non-finite pixel(s); "
              "nothing written", file=sys.stderr)
        failed.append(image.name)
        return False
    points = _points(sparse) if args.vis_points and vis is not None else None

    def picture(path, depth):
        save_depth_png(path, depth, value_range=args.vis_range, points=points)

    writes = [(o, w) for o, w in ((out, _write_npy), (vis, picture)) if o is not None]
    existing = [o for o, _ in writes if o.exists()]
    if existing and args.skip_existing and not args.force:  # a sample left half-done: only what is missing
        writes = [(o, w) for o, w in writes if o not in existing]
    elif existing and not args.force:  # written by another program while this one ran: not replaced
        print(f"error: {image}: {existing[0]} appeared while this run went on; it is not replaced (--force "
              "replaces it)", file=sys.stderr)
        failed.append(image.name)
        return False
    try:
        for o, write in writes:
            _save_atomic(o, lambda f, write=write: write(f, depth))
    except OSError as e:
        print(f"error: {image}: could not write {o} ({e.strerror or e})", file=sys.stderr)
        failed.append(image.name)
        return False
    against = ""
    gt = _gt_for(args.gt, image, args.image.is_dir())
    try:  # after the writes: a bad GT file costs the score, not the depth
        score = _score(gt, depth) if gt is not None else None
    except InputError as e:
        print(f"error: {image}: {e} (its depth was written, not scored)", file=sys.stderr)
        failed.append(image.name)
        score = None
    if score is not None:
        scores.append(score[:2])
        against = f"; against GT ({score[2]:.2f}..{score[3]:.2f} m): MAE {score[0]:.3f} m, RMSE {score[1]:.3f} m"
    print(f"{image.name}: {depth.shape[1]}x{depth.shape[0]} depth {depth.min():.3f}..{depth.max():.3f} m "
          f"-> {out} ({timing}){against}")
    return True


def _run(args, pairs, inputs, sampling) -> int:
    """The samples of ``pairs`` still to do, under the outputs' locks."""
    from .checkpoint import CheckpointError
    from .configs import ConfigError
    from .pipeline import InputError, Pipeline

    try:
        todo = _check_outputs(pairs, inputs, args.force, args.skip_existing)  # again: the outputs as they are now
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if len(todo) < len(pairs):
        print(f"{len(pairs) - len(todo)} of {len(pairs)} sample(s) already have their outputs: skipped")
    if not todo:
        return 0
    if len(pairs) == 1:  # one sample: read and check it before the model loads (seconds, not a minute)
        from .pipeline import prepare_image, prepare_sparse

        image, sparse = todo[0][:2]
        try:
            hw = prepare_image(image).shape[:2]
            prepare_sparse(sparse, hw)
            if args.gt is not None:
                _check_gt(_gt_for(args.gt, image, args.image.is_dir()), hw)
        except InputError as e:
            print(f"error: {image}: {e}", file=sys.stderr)
            return 2
    try:
        pipe = Pipeline.from_checkpoint(args.checkpoint, dtype=args.dtype,
                                        processing_resolution=args.processing_resolution, method=args.method,
                                        sampling=sampling)
    except (CheckpointError, ConfigError) as e:  # ConfigError: e.g. more --steps than the scheduler has
        print(f"error: {e}", file=sys.stderr)
        return 2
    failed: list[str] = []
    written = 0
    scores: list[tuple[float, float]] = []
    folder_mode = args.image.is_dir()
    size = args.batch_size if pipe.runner.batches else 1
    if folder_mode:
        batched = f", in batches of up to {size} of one size" if size > 1 else ""
        print(f"{pipe.method} at processing resolution {pipe.processing_resolution or 'native'}: "
              f"{len(todo)} sample(s) to {args.out}{batched}")
        if size < args.batch_size:
            print(f"{pipe.method} runs one sample at a time: --batch-size {args.batch_size} is not used")
    for chunk, pad_to in _chunks(pipe, todo, size, failed):
        t0 = time.perf_counter()
        try:
            predictions = pipe.run([prepared for _, prepared, _ in chunk], pad_to=pad_to)
        except InputError as e:  # e.g. the batch's forward does not fit in memory: each sample alone
            if len(chunk) == 1 and not pad_to:
                print(f"error: {chunk[0][0][0]}: {e}", file=sys.stderr)
                failed.append(chunk[0][0][0].name)
                continue
            print(f"warning: a batch of {max(len(chunk), pad_to or 0)} did not run ({e}); its samples run one at a "
                  "time", file=sys.stderr)
            for sample, prepared, read_s in chunk:
                t0 = time.perf_counter()
                try:
                    (prediction,) = pipe.run([prepared])
                except InputError as e:
                    print(f"error: {sample[0]}: {e}", file=sys.stderr)
                    failed.append(sample[0].name)
                    continue
                timing = f"{time.perf_counter() - t0 + read_s:.2f} s" + (", including compilation"
                                                                         if pipe.last_call_compiled else "")
                written += _save_sample(args, sample, prediction.depth, timing, failed, scores)
            continue
        seconds = (time.perf_counter() - t0 + sum(t for *_, t in chunk)) / len(chunk)  # with each one's reading
        timing = f"{seconds:.2f} s" + (f" per sample, batch of {len(chunk)}" if len(chunk) > 1 else "") + \
            (", including compilation" if pipe.last_call_compiled else "")
        for (sample, _, _), prediction in zip(chunk, predictions):
            written += _save_sample(args, sample, prediction.depth, timing, failed, scores)
    if failed:
        shown = ", ".join(failed[:10]) + (f", and {len(failed) - 10} more" if len(failed) > 10 else "")
        print(f"{len(failed)} of {len(todo)} sample(s) failed: {shown} (the reasons are above)", file=sys.stderr)
    if folder_mode:
        mean = (f"; mean over them against GT: MAE {np.mean([m for m, _ in scores]):.3f} m, "
                f"RMSE {np.mean([r for _, r in scores]):.3f} m" if scores else "")
        print(f"{written} of {len(todo)} sample(s) written to {args.out}{mean}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(restart_for_cpu=True))
