"""The multimodal prompt encoder: words and image slots interleaved in prompt order.

Prompt arrays (envs/tabletop/prompts.py), unbatched shapes shown, B leading when batched:
  tokens i32 [L], img_ref i32 [L] (bank index for IMG tokens, -1 otherwise), mask bool [L],
  bank_images u8 [1+K, V, H, W, 3], bank_mask bool [1+K].

Only referenced bank images are encoded: `gather_prompt_images` picks the first `max_images` IMG
tokens of a prompt (M = cfg.prompt.max_images, static) and their bank images [M, V, H, W, 3]; the caller
runs the shared vision encoder V on them, pools each to ONE token, and `PromptEncoder` scatters those
tokens back to their prompt positions. An IMG token beyond the first M, or pointing at a bank slot with
bank_mask False, gets no image feature (only its IMG word embedding): size M to the task suite's
largest prompt (`count_prompt_images` tells, host-side).
With `grid` = (gh, gw) (model config prompt.image_grid), each image ALSO gives V*gh*gw spatial tokens:
its patch tokens average-pooled to a gh x gw grid per view (`ImageGrid`), appended after the L prompt
positions with the IMG slot's position embedding, so a scene image says where things are and not only
what is in it (one mean-pooled token cannot: docs/training.md, session 10).
Output: tokens [B, L + M*G, D] (G = V*gh*gw, 0 without a grid) with padded positions zeroed, and their
mask [B, L + M*G] (the prompt's mask, then each image's `valid` repeated G times).
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax.nn import layers

IMG = 1  # prompts.IMG; duplicated to keep nn/ free of env imports at module load


def gather_prompt_images(tokens, img_ref, mask, bank_images, bank_mask, max_images: int):
  """Unbatched. -> (positions i32 [M], valid bool [M], images [M, V, H, W, 3])."""
  chex.assert_rank([tokens, img_ref, mask], 1)
  is_img = (tokens == IMG) & mask
  # Stable sort puts image positions first in prompt order; positions past the count are padding.
  order = jnp.argsort(jnp.logical_not(is_img), stable=True)[:max_images]
  ref = jnp.clip(img_ref[order], 0, bank_images.shape[0] - 1)
  valid = is_img[order] & bank_mask[ref]
  return order.astype(jnp.int32), valid, bank_images[ref]


def count_prompt_images(tokens, mask) -> int:
  """Host-side: the most image tokens any prompt of a batch has (to check cfg.prompt.max_images)."""
  return int(np.max(np.sum((np.asarray(tokens) == IMG) & np.asarray(mask), axis=-1)))


class ImagePool(nn.Module):
  """Patch tokens [B, N, Dv] -> one token [B, D] per image (mean pool, then an MLP)."""
  width: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens):
    x = tokens.mean(axis=1)
    return layers.Mlp(self.width, self.width, self.dtype)(nn.LayerNorm(dtype=self.dtype)(x))


class ImageGrid(nn.Module):
  """Patch tokens [B, V*h*w, D] -> [B, V*gh*gw, D]: each view's patch grid average-pooled to gh x gw."""
  num_views: int
  patch_grid: tuple
  grid: tuple
  width: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens):
    (h, w), (gh, gw) = self.patch_grid, self.grid
    b, _, d = tokens.shape
    chex.assert_shape(tokens, (b, self.num_views * h * w, d))
    x = layers.resize_grid(tokens.reshape(b * self.num_views, h, w, d), (gh, gw))
    x = x.reshape(b, self.num_views * gh * gw, d)
    return nn.Dense(self.width, dtype=self.dtype)(nn.LayerNorm(dtype=self.dtype)(x))


class PromptEncoder(nn.Module):
  """tokens/mask [B, L], image features [B, M, D] at positions [B, M] (valid [B, M]), optional grid
  tokens [B, M, G, D] -> (tokens [B, L + M*G, D], mask [B, L + M*G])."""
  vocab_size: int
  width: int
  depth: int
  heads: int
  max_len: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens, mask, img_feat, img_pos, img_valid, grid_feat=None):
    chex.assert_rank([tokens, mask], 2)
    b, length = tokens.shape
    if length > self.max_len:
      raise ValueError(f'prompt length {length} exceeds max_len {self.max_len}')
    chex.assert_shape(img_feat, (b, img_pos.shape[1], self.width))
    words = nn.Embed(self.vocab_size, self.width, dtype=self.dtype, name='word_embed')(tokens)
    feat = jnp.where(img_valid[..., None], img_feat, 0).astype(self.dtype)
    scatter = jax.vmap(lambda f, p: jnp.zeros((length, self.width), self.dtype).at[p].add(f))
    x = words + scatter(feat, img_pos)
    pos = self.param('pos_embed', nn.initializers.normal(0.02), (self.max_len, self.width), jnp.float32)
    x = x + pos[:length].astype(self.dtype)
    if grid_feat is not None:
      m, g = grid_feat.shape[1:3]
      chex.assert_shape(grid_feat, (b, m, g, self.width))
      cell = self.param('grid_embed', nn.initializers.normal(0.02), (g, self.width), jnp.float32)
      slot = pos[jnp.clip(img_pos, 0, self.max_len - 1)]                       # [B, M, D]
      gx = grid_feat.astype(self.dtype) + cell.astype(self.dtype) + slot[:, :, None].astype(self.dtype)
      x = jnp.concatenate([x, gx.reshape(b, m * g, self.width)], 1)
      mask = jnp.concatenate([mask, jnp.repeat(img_valid, g, axis=1)], 1)
    x = layers.zero_padding(x, mask)
    x = layers.Fusion(self.depth, self.heads, self.dtype)(x, mask)
    return layers.zero_padding(x, mask), mask
