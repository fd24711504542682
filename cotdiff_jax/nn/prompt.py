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
Output: tokens [B, L, D] with padded positions zeroed, and the mask unchanged.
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


class PromptEncoder(nn.Module):
  """tokens/mask [B, L], image features [B, M, D] at positions [B, M] (valid [B, M]) -> [B, L, D]."""
  vocab_size: int
  width: int
  depth: int
  heads: int
  max_len: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens, mask, img_feat, img_pos, img_valid):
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
    x = layers.zero_padding(x, mask)
    x = layers.Fusion(self.depth, self.heads, self.dtype)(x, mask)
    return layers.zero_padding(x, mask)
