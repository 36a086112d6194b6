"""The empty-prompt CLIP embedding ``[77, D]`` Marigold-E2E was trained with."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ssd_jax.runtime.reading import read_npy


class EmbeddingError(ValueError):
    """A text encoder or embedding file that cannot give the empty-prompt embedding; the message names it."""


def empty_prompt_embedding(pipeline_dir: str | Path) -> np.ndarray:
    """Tokenise "" padded to the tokenizer's max length (77), run the CLIP text encoder: ``[77, D]``."""
    import torch
    from transformers import CLIPTextModel, CLIPTokenizer

    d = Path(pipeline_dir)
    weights = [d / "text_encoder" / n for n in ("model.safetensors", "model.safetensors.index.json")]
    if not any(w.is_file() for w in weights):
        pickles = sorted(p.name for p in (d / "text_encoder").glob("*.bin"))
        found = f" (it holds {', '.join(pickles)}: a pickle, which is never loaded: it can run code)" if pickles else ""
        raise EmbeddingError(f"{d / 'text_encoder'} has no model.safetensors{found}; pass --text-embedding FILE.npy "
                             "([77, D]) or re-save the text encoder with safetensors")
    try:
        tokenizer = CLIPTokenizer.from_pretrained(d / "tokenizer")
        encoder = CLIPTextModel.from_pretrained(d / "text_encoder", torch_dtype=torch.float32, use_safetensors=True).eval()
        tokens = tokenizer("", padding="max_length", max_length=tokenizer.model_max_length, truncation=True,
                           return_tensors="pt")
        with torch.no_grad():
            emb = encoder(tokens.input_ids)[0]
    except Exception as e:  # transformers raises many types for a damaged tokenizer or encoder folder
        reason = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise EmbeddingError(f"{d / 'text_encoder'} + {d / 'tokenizer'} cannot compute the empty-prompt embedding "
                             f"({type(e).__name__}: {reason}); pass --text-embedding FILE.npy ([77, D])") from None
    return emb[0].float().numpy()


def load_embedding_file(path: str | Path, dim: int) -> np.ndarray:
    """``.npy`` of shape ``[77, D]`` or ``[1, 77, D]`` -> float32 ``[77, D]``, D checked."""
    path = Path(path)
    emb = read_npy(path, EmbeddingError, "text embedding file")
    if not np.issubdtype(emb.dtype, np.floating):
        raise EmbeddingError(f"text embedding file {path} must hold a float [77, {dim}] array, "
                             f"got {emb.dtype}")
    if emb.ndim == 3 and emb.shape[0] == 1:
        emb = emb[0]
    check_embedding(emb, dim, str(path))
    return emb.astype(np.float32)


def check_embedding(emb: np.ndarray, dim: int, what: str) -> None:
    if emb.ndim != 2 or emb.shape[1] != dim:
        raise EmbeddingError(f"{what}: text embedding must be [77, {dim}] or [1, 77, {dim}] "
                             f"(the UNet's cross_attention_dim), got {list(emb.shape)}")
    if emb.shape[0] != 77:
        raise EmbeddingError(f"{what}: Marigold-E2E uses the 77-token (padded) empty-prompt embedding, got "
                             f"{emb.shape[0]} tokens")
    if not np.all(np.isfinite(emb)):
        raise EmbeddingError(f"{what}: text embedding contains NaN or inf")
