"""D: the mask predictor (stage-1 pretext task, paper Sec. 3.2).

z_align [B, Nv, D] (one token per patch of x_i, V's (view, row, col) order) -> logits f32 [B, V, h, w] of
"this patch changes between x_i and x_{i+1}". Targets come from `vision.patch_change_target` of the keyframe
chain's change_mask; `diffusion.losses.mask_loss` is the loss.
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax.numpy as jnp

from cotdiff_jax.nn import layers


class MaskHead(nn.Module):
  num_views: int
  grid: tuple[int, int]  # (h, w) patches per view
  hidden: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, z_align):
    h, w = self.grid
    b = z_align.shape[0]
    chex.assert_shape(z_align, (b, self.num_views * h * w, None))
    x = layers.Mlp(self.hidden, 1, self.dtype)(nn.LayerNorm(dtype=self.dtype)(z_align))
    return x[..., 0].astype(jnp.float32).reshape(b, self.num_views, h, w)
