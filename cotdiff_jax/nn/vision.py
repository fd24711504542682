"""V: the shared vision encoder (x_0, x_i and prompt images all go through the same parameters).

images [B, V, H, W, 3] (u8 in [0, 255], or float already in [-1, 1]) -> patch tokens [B, V*h*w, D] with
h = H / patch, w = W / patch, in (view, row, col) order, so token v*h*w + r*w + c is patch (r, c) of
view v. Views get their own learned position and view embeddings; a few self-attention blocks over all
views' tokens jointly let the top and front views inform each other.
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from cotdiff_jax.nn import layers


STEM_IMPLS = ('conv', 'fused')   # VisionEncoder.stem_impl


class VisionEncoder(nn.Module):
  width: int
  patch: int
  depth: int
  heads: int
  num_views: int
  dtype: jnp.dtype = jnp.float32
  # 'conv' (lax convolutions) or 'fused': the same parameters and function, the stem as 27 shifted
  # multiply-adds in one elementwise pass and patchify as one matrix product, since cuDNN runs a
  # 3-to-12-channel full-resolution conv far below the card's bandwidth (session 43's profile: the stem
  # and patchify on the prompt's images were 17.5 of a stage-2 step's 84 ms).
  stem_impl: str = 'conv'

  @nn.compact
  def __call__(self, images):
    chex.assert_rank(images, 5)
    b, v, hh, ww, c = images.shape
    chex.assert_equal(v, self.num_views)
    chex.assert_equal(c, 3)
    p = self.patch
    if hh % p or ww % p:
      raise ValueError(f'image {hh}x{ww} is not a multiple of patch {p}')
    x = layers.to_unit_range(images).reshape(b * v, hh, ww, 3).astype(self.dtype)
    # A small stride-1 conv before patchifying sees edges across patch borders (object outlines matter
    # more here than textures), at little cost.
    if self.stem_impl == 'fused':
      x = FusedStem(max(self.width // 8, 8), self.dtype, name='stem')(x)
      x = nn.gelu(x)
      x = FusedPatchify(self.width, p, self.dtype, name='patchify')(x)
    elif self.stem_impl == 'conv':
      x = nn.Conv(max(self.width // 8, 8), (3, 3), dtype=self.dtype, name='stem')(x)
      x = nn.gelu(x)
      x = nn.Conv(self.width, (p, p), strides=(p, p), padding='VALID', dtype=self.dtype, name='patchify')(x)
    else:
      raise ValueError(f'stem_impl {self.stem_impl!r} is not one of {STEM_IMPLS}')
    h, w = hh // p, ww // p
    x = x.reshape(b, v, h * w, self.width)
    pos = self.param('pos_embed', nn.initializers.normal(0.02), (1, v, h * w, self.width), jnp.float32)
    view = self.param('view_embed', nn.initializers.normal(0.02), (1, v, 1, self.width), jnp.float32)
    x = (x + pos.astype(self.dtype) + view.astype(self.dtype)).reshape(b, v * h * w, self.width)
    for _ in range(self.depth):
      x = layers.SelfAttentionBlock(self.heads, dtype=self.dtype)(x)
    return nn.LayerNorm(dtype=self.dtype, name='out_norm')(x)


class FusedStem(nn.Module):
  """nn.Conv(features, (3, 3), padding SAME)'s parameters and function: [N, H, W, C] -> [N, H, W, F]."""
  features: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    n, hh, ww, c = x.shape
    kernel = self.param('kernel', nn.initializers.lecun_normal(), (3, 3, c, self.features), jnp.float32)
    bias = self.param('bias', nn.initializers.zeros_init(), (self.features,), jnp.float32)
    # Inputs and weights rounded to the compute dtype as nn.Conv does; the 27-term sum accumulates in
    # float32 (free: it never leaves the fusion).
    xp = jnp.pad(x.astype(self.dtype), ((0, 0), (1, 1), (1, 1), (0, 0))).astype(jnp.float32)
    k = kernel.astype(self.dtype).astype(jnp.float32)
    out = jnp.broadcast_to(bias.astype(self.dtype).astype(jnp.float32), (n, hh, ww, self.features))
    for i in range(3):
      for j in range(3):
        out = out + (xp[:, i:i + hh, j:j + ww, :, None] * k[i, j]).sum(-2)
    return out.astype(self.dtype)


class FusedPatchify(nn.Module):
  """nn.Conv(features, (p, p), strides p, VALID)'s parameters and function as one matrix product."""
  features: int
  patch: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    n, hh, ww, c = x.shape
    p = self.patch
    kernel = self.param('kernel', nn.initializers.lecun_normal(), (p, p, c, self.features), jnp.float32)
    bias = self.param('bias', nn.initializers.zeros_init(), (self.features,), jnp.float32)
    h, w = hh // p, ww // p
    patches = x.reshape(n, h, p, w, p, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, h, w, p * p * c)
    out = patches.astype(self.dtype) @ kernel.reshape(p * p * c, self.features).astype(self.dtype)
    return out + bias.astype(self.dtype)


def patch_grid(height: int, width: int, patch: int) -> tuple[int, int]:
  return height // patch, width // patch


# A patch counts as changed when at least this fraction of its pixels changed. Why not "half": objects
# are small against a patch (a 0.10 m block is ~6x6 pixels at 32x64, ~13x13 at 64x128), so almost no
# patch is half covered and a majority rule makes the target, and every IoU, empty.
PATCH_CHANGE_FRACTION = 0.125


def pool_mask(pixel_mask, patch: int):
  """Fraction of changed pixels per patch: bool [..., V, H, W] -> f32 [..., V, H/patch, W/patch]."""
  *lead, hh, ww = pixel_mask.shape
  m = pixel_mask.astype(jnp.float32).reshape(*lead, hh // patch, patch, ww // patch, patch)
  return m.mean(axis=(-3, -1))


def patch_change_target(pixel_mask, patch: int):
  """D's target: f32 {0, 1} [..., V, H/patch, W/patch], 1 where a patch has at least
  PATCH_CHANGE_FRACTION of its pixels changed."""
  return (pool_mask(pixel_mask, patch) >= PATCH_CHANGE_FRACTION).astype(jnp.float32)
