"""Convert between a diffusers Marigold pipeline folder and an ssd-jax checkpoint.

    python -m convert --src DIR --out CKPT [--text-embedding FILE.npy] [--prompt-padding do-not-pad|max-length]
        [--variant fp16] [--condition-mask] [--force]
    python -m convert --export CKPT --out DIR [--force]
"""

from __future__ import annotations

import argparse
import sys

from ssd_jax.checkpoint import CheckpointError, read_meta
from ssd_jax.configs import ConfigError
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.runtime.errors import no_space, os_error_line
from ssd_jax.runtime.paths import check_apart

from .pipeline_folder import export_pipeline, import_pipeline
from .safetensors_io import CheckpointFormatError
from .text_embedding import PADDINGS, EmbeddingError
from .weights import CheckpointMismatchError, NonFiniteWeightsError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m convert", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--src", help="diffusers pipeline folder (vae/, unet/, scheduler/, ...)")
    src.add_argument("--export", metavar="CKPT", help="ssd-jax checkpoint to export as a diffusers-style folder")
    p.add_argument("--out", required=True, help="checkpoint (with --src) or folder (with --export) to write")
    p.add_argument("--text-embedding", metavar="FILE.npy",
                   help="the empty prompt's CLIP embedding, .npy [T, D], for a --src pipeline folder that has no "
                        "text_encoder/ (convert.make_random writes one: text_embedding.npy)")
    p.add_argument("--prompt-padding", choices=sorted(PADDINGS),
                   help="how the empty prompt is tokenised: do-not-pad (2 tokens, Marigold v1-0's) or max-length "
                        "(77, Marigold-E2E's and SSD's); default: what the folder's model_index.json says it was "
                        "trained with, else max-length")
    p.add_argument("--variant", help="weights variant to read, e.g. fp16")
    p.add_argument("--condition-mask", action="store_true", default=None,
                   help="a conditional decoder initialised from the VAE takes the sparse depth x3 + a validity-mask "
                        "channel (default: the sparse depth x3, the paper's condition); a conditional_decoder/ folder "
                        "brings its own")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.export and (args.prompt_padding or args.text_embedding):
        p.error("--prompt-padding and --text-embedding are for --src (an export writes the checkpoint's embedding)")
    setup_logging(args.verbose)
    try:
        check_apart({"--out": args.out}, {"--src": args.src, "--export": args.export,
                                          "--text-embedding": args.text_embedding}, FileExistsError)
        if args.src:
            out = import_pipeline(args.src, args.out, args.text_embedding, args.variant, args.force,
                                  args.condition_mask, PADDINGS.get(args.prompt_padding))
            config = read_meta(out)["config"]
            family = {"marigold": "a Marigold model", "marigold-e2e": "a Marigold-E2E model"}.get(
                config.get("model_family"), "a model of unknown kind")
            print(f"wrote ssd-jax checkpoint {out} ({family}; empty prompt: {config['prompt_tokens']} tokens, "
                  f"{config['prompt_padding']}; --prompt-padding overrides it)")
        else:
            out = export_pipeline(args.export, args.out, args.force)
            print(f"wrote diffusers-style folder {out}")
    except (CheckpointFormatError, CheckpointMismatchError, CheckpointError, ConfigError, EmbeddingError, NonFiniteWeightsError,
            FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an unwritable --out, a full disk (what the tool wrote is removed)
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # Orbax wraps the errors of its writer threads
        if not no_space(e):
            raise
        print(f"error: no space left on device while writing {args.out} (nothing of it is left)", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
