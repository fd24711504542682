"""E: the frame-concat conditional denoising UNet (paper Sec. 3.3).

Call (all batched over B; V views, H x W pixels):
  x_t        f32 [B, V, H, W, 3]   noisy target frame, [-1, 1] scale
  t          i32 [B]               diffusion step index in [0, T)
  cond_frame f32 [B, V, H, W, 3]   conditioning frame in [-1, 1] (x_i forward, x_{i+1} backward)
  context    [B, Nc, Dc]           condition tokens: [z_align (Na); prompt (L)]
  context_mask bool [B, Nc]        True = visible (padding and dropped conditions are False)
  direction  i32 [B]               0 = forward (x_i -> x_{i+1}), 1 = backward (x_{i+1} -> x_i)
  drop_frame bool [B]              classifier-free guidance: blank the concatenated frame
-> prediction f32 [B, V, H, W, 3] (eps or v, per the diffusion config).

Views: every view is a separate image through the same convolutions (views folded into the batch, a
learned view embedding joins the time embedding), and the attention levels attend over all views'
pixels jointly, so top and front views of one subgoal stay consistent at little cost.
Frame concat (cfg.unet.frame_concat): the conditioning frame is concatenated with x_t along channels
(6 input channels); switched off (3 input channels), the frame reaches E only through its tokens in
z_align (S cross-attends to V(x_i)). Nothing else changes with the switch.
A space-to-depth stem (cfg.unet.stem) trades full-resolution convolutions for channels: it is what
keeps the default model near 1.5 GFLOP per forward at 64x128 x 2 views.
Spatial align (cfg.unet.spatial_align): z_align has one token per patch of x_i, and cross-attention
alone cannot use that, since the UNet's queries carry no position. With the switch on, z_align is also laid
out on its patch grid, resized to each down level and added there (zero-initialised, so an untrained
switch changes nothing): what S says changes at a patch lands on that patch. Dropping 'align' for
guidance zeroes it (the SuSIE rows, which never see S, get nothing from it).
Attention position (cfg.unet.attn_pos): without it the attention blocks' tokens carry no position
(a conv UNet's features know where they are only through padding), so every pixel of empty table asks
cross-attention the same question and gets the same answer, and "draw the object HERE, where the goal
scene or z_align's patch says" has no way in: the gpu-preset planner drew blurred copies of the moved
object at several places (docs/training.md, sessions 11 and 19). With the switch on, each token gets a
fixed code of its pixel position and view through a zero-initialised projection (an untrained switch
changes nothing); an absent key (configs saved before it existed) means off.
Scene concat (cfg.unet.scene_concat): rearrange prompts show the goal scene, an image of the dragged
objects at their targets rendered by the observation's own cameras, so where each object goes is a pixel
of that image at the very pixel where E must draw it. Through the prompt encoder it reaches E only as
pooled tokens, and four ways of adding "where" to those paths gave nothing at tiny scale (docs/training.md,
sessions 10 and 19). With the switch on, the scene image and a presence plane (4 channels; zeros for
prompts without a scene) join x_t and the frame along channels, pixel-aligned like the frame. It is part
of the prompt: dropping 'prompt' for guidance zeroes it. An absent key means off.
Start concat (cfg.unet.start_concat): x_0, the episode's first frame, joins the input the same way (3
channels, after the scene's). rearrange_then_restore's restore half must put objects back where x_0 has
them, and the goal scene shows only the rearranged layout; S reads x_0, but only as tokens. x_0 is what S
reads beside x_i, so dropping 'align' for guidance zeroes it too (the SuSIE rows, which never see S, never
see x_0). An absent key means off.
A learned null token is always visible in the context, so dropping every condition leaves attention
well defined (the unconditional branch of guidance).
"""
from __future__ import annotations

from typing import Sequence

import chex
import flax.linen as nn
import jax.numpy as jnp

from cotdiff_jax.nn import layers


SCENE_CHANNELS = 4   # the goal scene's RGB in [-1, 1], then 1 where the prompt has a scene
START_CHANNELS = 3   # x_0's RGB in [-1, 1]


def scene_planes(bank_images, bank_mask, scene_index: int = 0):
  """The goal scene of each prompt as E's extra input planes: bank_images u8 [B, S, V, H, W, 3],
  bank_mask bool [B, S] -> f32 [B, V, H, W, SCENE_CHANNELS]; all zeros where the prompt has no scene."""
  chex.assert_rank(bank_images, 6)
  has = bank_mask[:, scene_index][:, None, None, None, None]
  rgb = jnp.where(has, layers.to_unit_range(bank_images[:, scene_index]), 0.0)
  flag = jnp.broadcast_to(has, rgb.shape[:-1] + (1,)).astype(jnp.float32)
  return jnp.concatenate([rgb.astype(jnp.float32), flag], -1)


def _groups(ch: int) -> int:
  for g in (8, 4, 2, 1):
    if ch % g == 0:
      return g
  return 1


class ResBlock(nn.Module):
  out: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, temb):
    h = nn.silu(nn.GroupNorm(_groups(x.shape[-1]), dtype=self.dtype)(x))
    h = nn.Conv(self.out, (3, 3), dtype=self.dtype)(h)
    # FiLM-style scale and shift from the time/direction/view embedding.
    ss = nn.Dense(2 * self.out, dtype=self.dtype)(nn.silu(temb))[:, None, None, :]
    scale, shift = jnp.split(ss, 2, -1)
    h = nn.GroupNorm(_groups(self.out), dtype=self.dtype)(h) * (1 + scale) + shift
    h = nn.Conv(self.out, (3, 3), dtype=self.dtype, kernel_init=nn.initializers.zeros)(nn.silu(h))
    if x.shape[-1] != self.out:
      x = nn.Conv(self.out, (1, 1), dtype=self.dtype, name='skip')(x)
    return x + h


class AttnBlock(nn.Module):
  """Joint self-attention over all views' pixels, then cross-attention to the condition tokens.
  pos: each pixel token first gets its position (layers.position_code_2d and its view, through a
  zero-initialised projection), so attention can tell two pixels of equal content apart."""
  heads: int
  num_views: int
  dtype: jnp.dtype = jnp.float32
  pos: bool = False
  attn_impl: str = 'xla'      # layers.ATTN_IMPLS: how attention runs, not what it computes

  @nn.compact
  def __call__(self, x, context, context_mask):
    bv, h, w, c = x.shape
    b = bv // self.num_views
    tok = x.reshape(b, self.num_views * h * w, c)
    if self.pos:
      code = layers.position_code_2d(h, w)
      view = jnp.repeat(jnp.eye(self.num_views, dtype=jnp.float32), h * w, axis=0)
      code = jnp.concatenate([jnp.tile(code, (self.num_views, 1)), view], -1)      # [V*h*w, 4F+V]
      tok = tok + nn.Dense(c, dtype=self.dtype, kernel_init=nn.initializers.zeros, name='pos_in')(
          code.astype(self.dtype))[None]
    tok = layers.SelfAttentionBlock(self.heads, mlp_ratio=2, dtype=self.dtype, attn_impl=self.attn_impl)(tok)
    tok = layers.CrossAttentionBlock(self.heads, mlp_ratio=2, dtype=self.dtype,
                                     attn_impl=self.attn_impl)(tok, context, context_mask)
    return tok.reshape(bv, h, w, c)


def space_to_depth(x, s: int):
  if s == 1:
    return x
  b, h, w, c = x.shape
  x = x.reshape(b, h // s, s, w // s, s, c).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, h // s, w // s, s * s * c)


def depth_to_space(x, s: int):
  if s == 1:
    return x
  b, h, w, c = x.shape
  x = x.reshape(b, h, w, s, s, c // (s * s)).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, h * s, w * s, c // (s * s))


class UNet(nn.Module):
  base: int
  mults: Sequence[int]
  num_res: int
  attn_levels: Sequence[int]  # level indices (0 = after the stem) with attention blocks
  heads: int
  num_views: int
  frame_concat: bool
  stem: int = 2               # space-to-depth factor of the input (1 = none)
  dtype: jnp.dtype = jnp.float32
  align_grid: tuple = ()      # (h, w) patch grid of z_align: spatial align on; () = off
  attn_pos: bool = False      # attention tokens know their pixel's position (AttnBlock.pos)
  scene_concat: bool = False  # the goal scene's planes [B, V, H, W, SCENE_CHANNELS] join the input
  start_concat: bool = False  # x_0 [B, V, H, W, START_CHANNELS] joins the input, after the scene
  attn_impl: str = 'xla'      # AttnBlock.attn_impl

  @nn.compact
  def __call__(self, x_t, t, cond_frame, context, context_mask, direction, drop_frame, spatial=None,
               scene=None, start=None):
    """spatial: [B, V*h*w, D] per-patch tokens (z_align with its drop applied), used when align_grid.
    scene: [B, V, H, W, SCENE_CHANNELS] goal-scene planes (scene_planes, its drop applied), used when
    scene_concat. start: [B, V, H, W, START_CHANNELS] x_0 in [-1, 1] (its drop applied), used when
    start_concat."""
    chex.assert_rank(x_t, 5)
    b, v, hh, ww, c = x_t.shape
    chex.assert_equal(v, self.num_views)
    chex.assert_shape([t, direction, drop_frame], (b,))
    chex.assert_shape(context_mask, (b, context.shape[1]))
    inp = x_t.astype(self.dtype)
    if self.frame_concat:
      chex.assert_equal_shape([x_t, cond_frame])
      frame = jnp.where(drop_frame[:, None, None, None, None], 0.0, cond_frame).astype(self.dtype)
      inp = jnp.concatenate([inp, frame], -1)
    if self.scene_concat:
      chex.assert_shape(scene, (b, v, hh, ww, SCENE_CHANNELS))
      inp = jnp.concatenate([inp, scene.astype(self.dtype)], -1)
    if self.start_concat:
      chex.assert_shape(start, (b, v, hh, ww, START_CHANNELS))
      inp = jnp.concatenate([inp, start.astype(self.dtype)], -1)
    h = space_to_depth(inp.reshape(b * v, hh, ww, inp.shape[-1]), self.stem)

    tdim = 4 * self.base
    temb = layers.sinusoidal_embedding(t, self.base)
    temb = layers.Mlp(tdim, tdim, self.dtype, name='time_mlp')(temb.astype(self.dtype))
    temb = temb + nn.Embed(2, tdim, dtype=self.dtype, name='direction_embed')(direction)
    temb = jnp.repeat(temb, v, axis=0)  # [B*V, tdim], view-major inside each example
    temb = temb + jnp.tile(nn.Embed(v, tdim, dtype=self.dtype, name='view_embed')(jnp.arange(v)), (b, 1))

    null = self.param('null_token', nn.initializers.normal(0.02), (1, 1, context.shape[-1]), jnp.float32)
    ctx = jnp.concatenate([jnp.broadcast_to(null, (b, 1, context.shape[-1])).astype(self.dtype),
                           context.astype(self.dtype)], 1)
    ctx_mask = jnp.concatenate([jnp.ones((b, 1), bool), context_mask], 1)

    def attn(x, name):
      return AttnBlock(self.heads, v, self.dtype, pos=self.attn_pos, attn_impl=self.attn_impl,
                       name=name)(x, ctx, ctx_mask)

    h = nn.Conv(self.base, (3, 3), dtype=self.dtype, name='conv_in')(h)
    grid = None
    if self.align_grid:
      gh, gw = self.align_grid
      chex.assert_shape(spatial, (b, v * gh * gw, None))
      grid = spatial.astype(self.dtype).reshape(b * v, gh, gw, spatial.shape[-1])
      grid = nn.Dense(self.base, dtype=self.dtype, name='align_in')(nn.LayerNorm(dtype=self.dtype)(grid))
    skips = []
    for lvl, m in enumerate(self.mults):
      for r in range(self.num_res):
        h = ResBlock(self.base * m, self.dtype, name=f'down_{lvl}_{r}')(h, temb)
        if grid is not None and r == 0:
          h = h + nn.Dense(h.shape[-1], dtype=self.dtype, kernel_init=nn.initializers.zeros,
                           name=f'align_add_{lvl}')(layers.resize_grid(grid, h.shape[1:3]))
        if lvl in self.attn_levels:
          h = attn(h, f'down_attn_{lvl}_{r}')
      skips.append(h)
      if lvl < len(self.mults) - 1:
        h = nn.Conv(h.shape[-1], (3, 3), strides=(2, 2), dtype=self.dtype, name=f'downsample_{lvl}')(h)
    h = ResBlock(h.shape[-1], self.dtype, name='mid_0')(h, temb)
    h = attn(h, 'mid_attn')
    h = ResBlock(h.shape[-1], self.dtype, name='mid_1')(h, temb)
    for lvl in reversed(range(len(self.mults))):
      m = self.mults[lvl]
      if lvl < len(self.mults) - 1:
        # Nearest upsampling without a conv: the ResBlock after the skip concat does the mixing, and a
        # conv at the finer resolution with the coarser width would be the UNet's costliest layer.
        h = jnp.repeat(jnp.repeat(h, 2, axis=1), 2, axis=2)
      h = jnp.concatenate([h, skips[lvl]], -1)
      for r in range(self.num_res):
        h = ResBlock(self.base * m, self.dtype, name=f'up_{lvl}_{r}')(h, temb)
        if lvl in self.attn_levels:
          h = attn(h, f'up_attn_{lvl}_{r}')
    h = nn.silu(nn.GroupNorm(_groups(h.shape[-1]), dtype=self.dtype, name='norm_out')(h))
    h = nn.Conv(3 * self.stem * self.stem, (3, 3), dtype=self.dtype, name='conv_out',
                kernel_init=nn.initializers.zeros)(h)
    out = depth_to_space(h, self.stem).reshape(b, v, hh, ww, 3)
    return out.astype(jnp.float32)
