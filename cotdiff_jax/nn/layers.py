"""Building blocks shared by every model: attention blocks, embeddings, dtype handling.

Conventions: tokens are [B, N, D]; a key mask is bool [B, Nk] (True = real token). Blocks are pre-LayerNorm
residual. `dtype` is the compute dtype (float32 or bfloat16); parameters are always float32.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

DTYPES = {'float32': jnp.float32, 'bfloat16': jnp.bfloat16}


def compute_dtype(name: str):
  if name not in DTYPES:
    raise ValueError(f'dtype must be one of {tuple(DTYPES)}, got {name!r}')
  return DTYPES[name]


def attention_mask(key_mask):
  """bool [B, Nk] -> [B, 1, 1, Nk], broadcast over heads and queries (what flax attention expects)."""
  return key_mask[:, None, None, :]


# How attention runs, not what it computes: 'xla' (flax's dot_product_attention: the score array is
# materialised and softmaxed in separate kernels, 10 of a stage-2 step's 84 ms in session 43's profile) or
# 'cudnn' (jax.nn.dot_product_attention's fused kernel; GPU and bf16 only).
ATTN_IMPLS = ('xla', 'cudnn')


def fused_attention(query, key, value, mask=None, implementation: str | None = 'cudnn'):
  """flax attention_fn through jax.nn.dot_product_attention: [B, T, N, H] -> [B, T, N, H].

  Three cuDNN limits are padded around, each so that the real outputs are unchanged:
  - head widths must be multiples of 8 (E's are 12 and 20): heads get zero columns, which add nothing to
    q.k and are cut off the values again; the scale stays 1/sqrt(H) of the real width;
  - a mask must not be broadcast along the query or key axis (flax hands over [B, 1, 1, Tk] key masks):
    it is spelled out to [B, N|1, Tq, Tk];
  - training with a mask needs even sequence lengths (E's keys are 256 image tokens plus 33 context
    tokens): an odd key axis gets one masked-out key, an odd query axis one extra row that is cut off."""
  _, t, _, h = query.shape
  s = key.shape[1]
  # Only the masked path needs even lengths, and there a padded key can be masked out.
  pad_t, pad_s = (t % 2, s % 2) if mask is not None else (0, 0)
  pad_h = -h % 8
  query = jnp.pad(query, [(0, 0), (0, pad_t), (0, 0), (0, pad_h)])
  key, value = (jnp.pad(x, [(0, 0), (0, pad_s), (0, 0), (0, pad_h)]) for x in (key, value))
  if mask is not None:
    mask = jnp.broadcast_to(mask, mask.shape[:2] + (t, s))
    mask = jnp.pad(mask, [(0, 0), (0, 0), (0, 0), (0, pad_s)], constant_values=False)
    mask = jnp.pad(mask, [(0, 0), (0, 0), (0, pad_t), (0, 0)], mode='edge')
  out = jax.nn.dot_product_attention(query, key, value, mask=mask, scale=1.0 / math.sqrt(h),
                                     implementation=implementation)
  return out[:, :t, :, :h]


def attention_fn(impl: str):
  if impl == 'xla':
    return nn.dot_product_attention
  if impl == 'cudnn':
    return fused_attention
  raise ValueError(f'attention implementation {impl!r} is not one of {ATTN_IMPLS}')


def sinusoidal_embedding(t, dim: int, max_period: float = 10000.0):
  """f32 [B, dim] sinusoidal features of (possibly non-integer) timesteps t [B]."""
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  args = jnp.asarray(t, jnp.float32)[:, None] * freqs[None]
  return jnp.concatenate([jnp.cos(args), jnp.sin(args)], -1)


def position_code_2d(h: int, w: int, freqs: int = 6):
  """f32 [h*w, 4*freqs]: fixed Fourier features (sin, cos at 2^k pi, k < freqs) of each cell centre's
  (row, col) scaled to [0, 1], row-major. The same code for any resolution of one image, so a cell of a
  coarse level and the pixels under it get nearby codes."""
  ys = (jnp.arange(h, dtype=jnp.float32) + 0.5) / h
  xs = (jnp.arange(w, dtype=jnp.float32) + 0.5) / w
  yy, xx = jnp.meshgrid(ys, xs, indexing='ij')
  f = (2.0 ** jnp.arange(freqs, dtype=jnp.float32)) * math.pi
  ang = jnp.concatenate([yy.reshape(-1, 1) * f, xx.reshape(-1, 1) * f], -1)
  return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], -1)


class Mlp(nn.Module):
  hidden: int
  out: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = nn.Dense(self.hidden, dtype=self.dtype)(x)
    x = nn.gelu(x)
    return nn.Dense(self.out, dtype=self.dtype)(x)


class SelfAttentionBlock(nn.Module):
  """x [B, N, D], key_mask bool [B, N] or None -> [B, N, D]. Masked keys are never attended to."""
  heads: int
  mlp_ratio: int = 4
  dtype: jnp.dtype = jnp.float32
  attn_impl: str = 'xla'

  @nn.compact
  def __call__(self, x, key_mask=None):
    d = x.shape[-1]
    mask = None if key_mask is None else attention_mask(key_mask)
    h = nn.LayerNorm(dtype=self.dtype)(x)
    x = x + nn.MultiHeadDotProductAttention(num_heads=self.heads, dtype=self.dtype,
                                            attention_fn=attention_fn(self.attn_impl))(h, h, mask=mask)
    h = nn.LayerNorm(dtype=self.dtype)(x)
    return x + Mlp(d * self.mlp_ratio, d, self.dtype)(h)


class CrossAttentionBlock(nn.Module):
  """Queries q [B, Nq, D] attend to kv [B, Nk, Dk] (key mask [B, Nk] or None) -> [B, Nq, D]."""
  heads: int
  mlp_ratio: int = 4
  dtype: jnp.dtype = jnp.float32
  attn_impl: str = 'xla'

  @nn.compact
  def __call__(self, q, kv, key_mask=None):
    d = q.shape[-1]
    mask = None if key_mask is None else attention_mask(key_mask)
    hq = nn.LayerNorm(dtype=self.dtype)(q)
    hk = nn.LayerNorm(dtype=self.dtype)(kv)
    q = q + nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=d, out_features=d,
                                            dtype=self.dtype,
                                            attention_fn=attention_fn(self.attn_impl))(hq, hk, mask=mask)
    h = nn.LayerNorm(dtype=self.dtype)(q)
    return q + Mlp(d * self.mlp_ratio, d, self.dtype)(h)


class Fusion(nn.Module):
  """A stack of `depth` self-attention blocks and a final LayerNorm (the paper's 'fusion module')."""
  depth: int
  heads: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, key_mask=None):
    for _ in range(self.depth):
      x = SelfAttentionBlock(self.heads, dtype=self.dtype)(x, key_mask)
    return nn.LayerNorm(dtype=self.dtype)(x)


def zero_padding(x, mask):
  """Zero the tokens of padded positions, so nothing downstream can read them even without a mask."""
  return jnp.where(mask[..., None], x, jnp.zeros((), x.dtype))


def resize_grid(x, size):
  """[N, h, w, C] -> [N, H, W, C]: nearest upsampling, or mean pooling, by integer factors."""
  (h, w), (hh, ww) = x.shape[1:3], size
  for axis, a, big in ((1, h, hh), (2, w, ww)):
    if big >= a:
      if big % a:
        raise ValueError(f'cannot resize a grid of {a} to {big} along axis {axis}')
      x = jnp.repeat(x, big // a, axis=axis)
    else:
      if a % big:
        raise ValueError(f'cannot resize a grid of {a} to {big} along axis {axis}')
      shape = x.shape[:axis] + (big, a // big) + x.shape[axis + 1:]
      x = x.reshape(shape).mean(axis=axis + 1)
  return x


def to_unit_range(images):
  """u8 images in [0, 255] -> f32 [-1, 1]; float images are taken as already in [-1, 1]."""
  if jnp.issubdtype(images.dtype, jnp.integer):
    return images.astype(jnp.float32) / 127.5 - 1.0
  return images.astype(jnp.float32)


def num_params(tree) -> int:
  return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))
