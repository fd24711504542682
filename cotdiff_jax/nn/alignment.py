"""S: the triple semantic alignment module S(x_0, x_i, P) (paper Sec. 3.2).

x_i is always a frame that exists at planning time (the current observation or the last generated
subgoal), never the frame E is asked to generate: S has no argument for the target.

Inputs (Nv = V*h*w visual tokens, L prompt tokens, D width):
  v0, vi  [B, Nv, D]  V(x_0), V(x_i)
  p       [B, L, D]   encoded prompt, pmask bool [B, L]
Steps:
  z_0 = Fusion_0([v0; p]), z_i = Fusion_i([vi; p])                       (self-attention, prompt masked)
  z_contrast = CrossAttn(q = z_i[:Nv], kv = z_0)                          what changed since x_0
  z_progress = Fusion_p([z_contrast; p])[:Nv]                             progress w.r.t. the prompt
  z_align    = CrossAttn(q = z_progress, kv = vi)                         grounded back on x_i
Output z_align [B, Nv, D]: one token per patch of x_i (token n is patch n of V's (view, row, col) order),
so the mask head D reads change logits straight off it and no padding reaches E.
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from cotdiff_jax.nn import layers


class TripleAlignment(nn.Module):
  fusion_depth: int
  progress_depth: int
  cross_depth: int
  heads: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, v0, vi, p, pmask):
    chex.assert_equal_shape([v0, vi])
    chex.assert_rank([v0, p], 3)
    b, nv, d = vi.shape
    chex.assert_shape(p, (b, None, d))
    full_mask = jnp.concatenate([jnp.ones((b, nv), bool), pmask], 1)
    seg = self.param('segment_embed', nn.initializers.normal(0.02), (3, d), jnp.float32).astype(self.dtype)
    # Segment embeddings tell fusion blocks which tokens are the frame and which the prompt.
    z0 = layers.Fusion(self.fusion_depth, self.heads, self.dtype, name='fusion_0')(
        jnp.concatenate([v0 + seg[0], p + seg[2]], 1), full_mask)
    zi = layers.Fusion(self.fusion_depth, self.heads, self.dtype, name='fusion_i')(
        jnp.concatenate([vi + seg[1], p + seg[2]], 1), full_mask)
    zc = zi[:, :nv]
    for k in range(self.cross_depth):
      zc = layers.CrossAttentionBlock(self.heads, dtype=self.dtype, name=f'contrast_{k}')(zc, z0, full_mask)
    zp = layers.Fusion(self.progress_depth, self.heads, self.dtype, name='fusion_progress')(
        jnp.concatenate([zc, p + seg[2]], 1), full_mask)[:, :nv]
    za = zp
    for k in range(self.cross_depth):
      za = layers.CrossAttentionBlock(self.heads, dtype=self.dtype, name=f'align_{k}')(za, vi)
    return nn.LayerNorm(dtype=self.dtype, name='out_norm')(za)
