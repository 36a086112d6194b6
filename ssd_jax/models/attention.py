"""Attention: the diffusers ``Attention`` layer, the SD2 transformer blocks, and the kernel.

Tokens are ``[B, N, C]``; heads are split as ``[B, N, heads, head_dim]`` (diffusers'
``view(B, N, heads, head_dim)``). Attention logits and the softmax are float32 whatever the
compute dtype, so diffusers' ``upcast_attention`` / ``upcast_softmax`` always hold.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from .layers import Dtype, GroupNorm, conv, default_conv_algorithm, dense

# Queries per block in the memory-efficient path: bounds the [heads, q, k] logits buffer.
QUERY_CHUNK = 1024


def _attention_block(q, k, v):
    """Softmax attention of one query block. q [B,Q,H,D] (pre-scaled), k/v [B,K,H,D] -> [B,Q,H,D]."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
    logits = logits - jnp.max(logits, axis=-1, keepdims=True)
    weights = jnp.exp(logits)
    denom = jnp.sum(weights, axis=-1)  # [B,H,Q]
    out = jnp.einsum("bhqk,bkhd->bhqd", weights.astype(v.dtype), v, preferred_element_type=jnp.float32)
    out = out / denom[..., None]  # normalise after the value matmul: Q*D divisions, not Q*K
    return jnp.transpose(out, (0, 2, 1, 3)).astype(v.dtype)


def _cudnn_attention(q, k, v):
    """cuDNN's fused (flash) attention where a GPU offers it for these shapes and dtype, else None."""
    if jax.default_backend() != "gpu" or q.dtype not in (jnp.bfloat16, jnp.float16):
        return None
    try:
        return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
    except (ValueError, RuntimeError, NotImplementedError):  # e.g. head dim 512 of the VAE's attention
        return None


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, query_chunk: int = QUERY_CHUNK) -> jax.Array:
    """Scaled dot-product attention, ``softmax(q k^T / sqrt(D)) v``.

    q ``[B, Nq, H, D]``, k and v ``[B, Nk, H, D]`` -> ``[B, Nq, H, D]``. On a GPU with bf16/fp16
    compute this is cuDNN's fused attention when it supports the shapes. Otherwise queries beyond
    ``query_chunk`` are processed in blocks (``lax.map``) so the logits never exceed
    ``B * H * query_chunk * Nk`` floats, in the backward pass too (each block is rematerialised).
    """
    fused = _cudnn_attention(q, k, v)
    if fused is not None:
        return fused
    b, nq, h, d = q.shape
    q = q * jnp.asarray(1.0 / math.sqrt(d), q.dtype)
    if nq <= query_chunk:
        return _attention_block(q, k, v)
    n_blocks = -(-nq // query_chunk)
    pad = n_blocks * query_chunk - nq
    qp = jnp.pad(q, ((0, 0), (0, pad), (0, 0), (0, 0)))
    blocks = qp.reshape(b, n_blocks, query_chunk, h, d).transpose(1, 0, 2, 3, 4)
    # Rematerialised per block: a backward recomputes each block's logits instead of keeping all of
    # them (at 640x480 the UNet's 4,800-token attention kept 0.9 GiB per layer: logits and weights).
    block = jax.checkpoint(_attention_block, prevent_cse=False)
    out = jax.lax.map(lambda qb: block(qb, k, v), blocks)
    out = out.transpose(1, 0, 2, 3, 4).reshape(b, n_blocks * query_chunk, h, d)
    return out[:, :nq]


class Attention(nn.Module):
    """diffusers ``Attention``: ``to_q``/``to_k``/``to_v`` (bias optional), ``to_out.0``.

    With ``norm_groups`` it is the VAE's mid-block attention: a ``group_norm`` on the input
    and a residual connection (diffusers ``residual_connection=True``).
    """

    heads: int
    dim_head: int
    qkv_bias: bool = False
    norm_groups: int | None = None
    norm_eps: float = 1e-6
    residual: bool = False
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None = None) -> jax.Array:
        """x ``[B, N, C]``, context ``[B, M, C_ctx]`` (None: self-attention) -> ``[B, N, C]``."""
        residual = x
        if self.norm_groups is not None:
            x = GroupNorm(self.norm_groups, self.norm_eps, self.dtype, name="group_norm")(x)
        ctx = x if context is None else context.astype(self.dtype)
        inner = self.heads * self.dim_head
        b, n, c = x.shape
        q = dense(inner, self.qkv_bias, self.dtype, "to_q")(x).reshape(b, n, self.heads, self.dim_head)
        k = dense(inner, self.qkv_bias, self.dtype, "to_k")(ctx).reshape(b, ctx.shape[1], self.heads, self.dim_head)
        v = dense(inner, self.qkv_bias, self.dtype, "to_v")(ctx).reshape(b, ctx.shape[1], self.heads, self.dim_head)
        out = dot_product_attention(q, k, v).reshape(b, n, inner)
        out = dense(c, True, self.dtype, "to_out.0")(out)
        if self.residual:
            out = out + residual.astype(out.dtype)
        return out


class GEGLU(nn.Module):
    """``proj`` to 2x inner width, split into (hidden, gate), ``hidden * gelu(gate)`` (exact erf)."""

    inner_dim: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        hidden, gate = jnp.split(dense(2 * self.inner_dim, True, self.dtype, "proj")(x), 2, axis=-1)
        return hidden * nn.gelu(gate, approximate=False)


class FeedForward(nn.Module):
    """diffusers ``FeedForward(activation_fn="geglu", mult=4)``: ``net.0`` GEGLU, ``net.2`` Linear."""

    dim: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = GEGLU(4 * self.dim, self.dtype, name="net.0")(x)
        return dense(self.dim, True, self.dtype, "net.2")(x)


class BasicTransformerBlock(nn.Module):
    """Self-attention, cross-attention, GEGLU feed-forward, each pre-LayerNorm (eps 1e-5) + residual."""

    dim: int
    heads: int
    dim_head: int
    dtype: Dtype = jnp.float32

    def _norm(self, name):
        return nn.LayerNorm(epsilon=1e-5, use_fast_variance=False, dtype=self.dtype, param_dtype=jnp.float32, name=name)

    @nn.compact
    def __call__(self, x, context):
        x = x + Attention(self.heads, self.dim_head, dtype=self.dtype, name="attn1")(self._norm("norm1")(x))
        x = x + Attention(self.heads, self.dim_head, dtype=self.dtype, name="attn2")(self._norm("norm2")(x), context)
        x = x + FeedForward(self.dim, self.dtype, name="ff")(self._norm("norm3")(x))
        return x


class Transformer2DModel(nn.Module):
    """diffusers ``Transformer2DModel`` on a feature map: GroupNorm (eps 1e-6, fixed in diffusers),
    ``proj_in``, transformer blocks, ``proj_out``, residual. Projections are Linear when
    ``use_linear_projection`` else 1x1 convs (same maths, different weight layout)."""

    heads: int
    dim_head: int
    num_layers: int = 1
    norm_groups: int = 32
    use_linear_projection: bool = True
    dtype: Dtype = jnp.float32
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x, context):
        """x ``[B, H, W, C]``, context ``[B, M, C_ctx]`` -> ``[B, H, W, C]``."""
        b, h, w, c = x.shape
        inner = self.heads * self.dim_head
        residual = x
        y = GroupNorm(self.norm_groups, 1e-6, self.dtype, name="norm")(x)
        if self.use_linear_projection:
            y = dense(inner, True, self.dtype, "proj_in")(y.reshape(b, h * w, c))
        else:
            y = conv(inner, 1, dtype=self.dtype, name="proj_in", algorithm=self.conv_algorithm)(y).reshape(b, h * w, inner)
        for i in range(self.num_layers):
            y = BasicTransformerBlock(inner, self.heads, self.dim_head, self.dtype, name=f"transformer_blocks.{i}")(y, context)
        if self.use_linear_projection:
            y = dense(c, True, self.dtype, "proj_out")(y).reshape(b, h, w, c)
        else:
            y = conv(c, 1, dtype=self.dtype, name="proj_out", algorithm=self.conv_algorithm)(y.reshape(b, h, w, inner))
        return y + residual.astype(y.dtype)
