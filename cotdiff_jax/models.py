"""Config -> modules, and the loss-ready apply helpers the training and evaluation code call.

    models = make_models(cfg)               # cfg = experiments.configs.model.model_config(preset)
    params = models.init(key)               # {'planner': ..., 'policy': ..., 'abstract': ...}
    pp = params['planner']                  # one tree: vision, image_pool, prompt, align, mask_head, unet

Planner (V, prompt encoder, S, D, E share one parameter tree; the top-level keys name the parts, so an
optimiser can freeze or re-weight them with optax.multi_transform):
    models.encode_prompt(pp, prompt) -> (prompt_tokens [B, L', D], prompt_mask bool [B, L'])
        (L' = L + max_images * V*gh*gw with prompt.image_grid = (gh, gw), else L)
    models.condition(pp, x0, xi, prompt) -> Condition(z_align, prompt_tokens, prompt_mask)
    models.episode_context(pp, x0, prompt) -> EpisodeContext(v0, prompt_tokens, prompt_mask), reused by
        models.condition(pp, None, xi, None, context) at every plan step of an episode
    models.align_apply(pp, x0, xi, prompt) -> z_align [B, Na, D]        (Na = V*h*w)
    models.mask_logits(pp, z_align) -> f32 [B, V, h, w]
    models.unet_apply(pp, x_t, t, cond_frame, z_align, prompt_tokens, prompt_mask, direction,
                      drop=None, train=False, rng=None, scene=None, start=None) -> f32 [B, V, H, W, 3]
        (scene = Condition.scene: the goal-scene planes, needed with unet.scene_concat;
         start = Condition.start: x_0's planes, needed with unet.start_concat)
    models.unet_cond(pp, x_t, t, cond_frame, cond, direction, drop=None, ...): the same under a
        Condition, passing every plane it carries
Policy and baseline (separate trees):
    models.policy_apply(params['policy'], obs, subgoal) -> logits dict
    models.abstract_apply(params['abstract'], obs, prompt) -> logits dict
    models.decode(logits) -> f32 [B, 6];  models.policy_loss(logits, action, symmetry_order, weight)
    models.push_target(head) -> 'spatula' | 'block' (what pick / place mean on push tasks)

Arrays: x0, xi, obs, subgoal, cond_frame: [B, V, H, W, 3], u8 (normalised inside) or float in [-1, 1];
x_t f32 [B, V, H, W, 3]; t i32 [B] in [0, T); direction i32 [B] (0 forward, 1 backward);
drop bool [B, 3] in guidance.COND_NAMES order (frame, align, prompt). `prompt` is a `Prompt`.
With train=True and drop=None, unet_apply samples the condition dropout of cfg.diffusion.cond_dropout
from rng (the classifier-free guidance training); with train=False nothing is dropped unless asked.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from cotdiff_jax.diffusion import guidance, schedules
from cotdiff_jax.nn import alignment, layers, mask_head, policy, prompt as prompt_lib, selector as selector_lib
from cotdiff_jax.nn import unet, vision
from envs.tabletop import assets, prompts


@struct.dataclass
class Prompt:
  tokens: jax.Array       # i32 [B, L]
  img_ref: jax.Array      # i32 [B, L]
  mask: jax.Array         # bool [B, L]
  bank_images: jax.Array  # u8 [B, 1+K, V, H, W, 3]
  bank_mask: jax.Array    # bool [B, 1+K]

  @classmethod
  def from_batch(cls, batch: dict, prefix: str = 'prompt_') -> 'Prompt':
    """From a dict with prompt_tokens / prompt_img_ref / prompt_mask / bank_images / bank_mask."""
    return cls(tokens=batch[prefix + 'tokens'], img_ref=batch[prefix + 'img_ref'],
               mask=batch[prefix + 'mask'], bank_images=batch['bank_images'], bank_mask=batch['bank_mask'])


def pad_prompt(tokens, img_ref, mask, length: int):
  """A sub-prompt [.., Ls] padded to the planner's prompt length [.., L]."""
  pad = length - tokens.shape[-1]
  if pad < 0:
    raise ValueError(f'sub-prompt of {tokens.shape[-1]} tokens exceeds the prompt length {length}')
  widths = [(0, 0)] * (tokens.ndim - 1) + [(0, pad)]
  return (jnp.pad(tokens, widths, constant_values=prompts.PAD), jnp.pad(img_ref, widths, constant_values=-1),
          jnp.pad(mask, widths, constant_values=False))


@struct.dataclass
class EpisodeContext:
  """What the planner's condition computes from x_0 and the prompt alone, once per episode: the closed
  loop re-plans from the same (x_0, P) at every step, and these are most of S's cost (docs/benchmarks.md)."""
  v0: jax.Array             # V(x_0) [B, Na, D]
  prompt_tokens: jax.Array  # [B, L', D]
  prompt_mask: jax.Array    # bool [B, L']
  scene: jax.Array | None = None   # f32 [B, V, H, W, 4] goal-scene planes (unet.scene_concat), else None
  start: jax.Array | None = None   # f32 [B, V, H, W, 3] x_0 in [-1, 1] (unet.start_concat), else None
  bank: jax.Array | None = None    # [B, Kb, D] pooled V tokens of the object bank (selector_context), else None
  # bool [B, Kb, 2]: the bank slots the selector's own earlier sub-prompts named (selector.memory; the
  # closed loop updates it at every plan step, planner.carry_memory), else None; memory_pending: those the
  # last plan step named, which join it once that step has changed the frame; memory_frame u8
  # [B, V, H, W, 3]: the frame that step saw
  memory: jax.Array | None = None
  memory_pending: jax.Array | None = None
  memory_frame: jax.Array | None = None


@struct.dataclass
class Condition:
  z_align: jax.Array        # [B, Na, D]
  prompt_tokens: jax.Array  # [B, L', D]
  prompt_mask: jax.Array    # bool [B, L']
  scene: jax.Array | None = None   # f32 [B, V, H, W, 4] goal-scene planes (unet.scene_concat), else None
  start: jax.Array | None = None   # f32 [B, V, H, W, 3] x_0 in [-1, 1] (unet.start_concat); zeros where
                                   # S is not run (condition_without_align); else None


class Planner(nn.Module):
  """V + prompt encoder + S + D + E under one parameter tree (see the module docstring)."""
  cfg: Any

  def setup(self):
    c = self.cfg
    dt = layers.compute_dtype(c.dtype)
    nv = len(c.views)
    d = c.token_width
    self.vision = vision.VisionEncoder(d, c.vision.patch, c.vision.depth, c.heads, nv, dt,
                                       stem_impl=model_option(c, 'vision.stem_impl'))
    self.image_pool = prompt_lib.ImagePool(d, dt)
    self.prompt = prompt_lib.PromptEncoder(c.vocab_size, d, c.prompt.depth, c.heads, c.prompt_len, dt)
    patches = vision.patch_grid(c.height, c.width, c.vision.patch)
    grid = prompt_image_grid(c)
    self.image_grid = prompt_lib.ImageGrid(nv, patches, grid, d, dt) if grid else None
    self.align = alignment.TripleAlignment(c.align.fusion_depth, c.align.progress_depth,
                                           c.align.cross_depth, c.heads, dt)
    self.mask_head = mask_head.MaskHead(nv, patches, c.mask_head.hidden, dt)
    u = c.unet
    # model_option: configs saved before unet.spatial_align / attn_pos / scene_concat / start_concat
    # existed mean off.
    self.unet = unet.UNet(u.base, tuple(u.mults), u.num_res, tuple(u.attn_levels), u.heads, nv,
                          u.frame_concat, u.stem, dt,
                          align_grid=patches if model_option(c, 'unet.spatial_align') else (),
                          attn_pos=bool(model_option(c, 'unet.attn_pos')),
                          scene_concat=scene_concat_of(c),
                          start_concat=bool(model_option(c, 'unet.start_concat')),
                          attn_impl=model_option(c, 'unet.attn_impl'))
    self.context_segment = self.param('context_segment', nn.initializers.normal(0.02), (2, d), jnp.float32)
    depth = model_option(c, 'selector.depth')
    self.selector = (selector_lib.StepSelector(model_option(c, 'selector.length'), c.vocab_size, depth, c.heads,
                                               dt, bool(model_option(c, 'selector.done_head')),
                                               bool(model_option(c, 'selector.memory')),
                                               bool(model_option(c, 'selector.copy_pointer')),
                                               bool(model_option(c, 'selector.locate')), (nv,) + tuple(patches))
                     if depth else None)

  def encode_prompt(self, tokens, img_ref, mask, bank_images, bank_mask):
    return policy.encode_prompt(self.vision, self.image_pool, self.prompt, self.cfg.prompt.max_images,
                                tokens, img_ref, mask, bank_images, bank_mask, self.image_grid)

  def align_tokens(self, x0, xi, ptok, pmask):
    return self.align(self.vision(x0), self.vision(xi), ptok, pmask)

  def vision_tokens(self, images):
    return self.vision(images)

  def align_from_reference(self, v0, xi, ptok, pmask):
    return self.align(v0, self.vision(xi), ptok, pmask)

  def mask_logits(self, z_align):
    return self.mask_head(z_align)

  def bank_tokens(self, bank_images):
    """[B, Kb, V, H, W, 3] -> [B, Kb, D]: each bank image as one pooled V token (as a prompt image)."""
    b, kb = bank_images.shape[:2]
    flat = bank_images.reshape((b * kb,) + bank_images.shape[2:])
    return self.image_pool(self.vision(flat)).reshape(b, kb, -1)

  def select(self, z_align, ptok, pmask, bank_images, bank_mask, through_align: bool = False, bank=None,
             frames=None, memory=None, prompt_ref=None, locate_frames=None):
    """The step selector's logits (nn/selector.py). Its inputs are behind stop_gradient (it is a head on
    a trained S), z_align excepted when through_align: then the 'select' stage fine-tunes S's alignment
    module too, which a sub-prompt planner's E never reads. bank: bank_tokens(bank_images) when the
    caller has them (an episode's context), else computed here. frames: (V(x_0), V(x_i)) where the
    model config's selector.frame_tokens is on. memory: bool [B, Kb, 2] where selector.memory is on.
    prompt_ref: the prompt's img_ref [B, L] where selector.copy_pointer is on. locate_frames: (V(x_0), V(x_i))
    where selector.locate is on."""
    if self.selector is None:
      raise ValueError('this planner has no step selector (model config selector.depth=0)')
    sg = jax.lax.stop_gradient
    z = z_align if through_align else sg(z_align)
    bank = self.bank_tokens(bank_images) if bank is None else bank
    frames = None if frames is None else tuple(sg(f) for f in frames)
    locate_frames = None if locate_frames is None else tuple(sg(f) for f in locate_frames)
    return self.selector(z, sg(ptok), pmask, sg(bank), bank_mask, frames, memory, prompt_ref, locate_frames)

  def denoise(self, x_t, t, cond_frame, z_align, ptok, pmask, direction, drop, scene=None, start=None):
    b = x_t.shape[0]
    chex.assert_shape(drop, (b, len(guidance.COND_NAMES)))
    seg = self.context_segment.astype(z_align.dtype)
    ctx = jnp.concatenate([z_align + seg[0], ptok.astype(z_align.dtype) + seg[1]], 1)
    na = z_align.shape[1]
    ctx_mask = jnp.concatenate([jnp.broadcast_to(~drop[:, 1:2], (b, na)), pmask & ~drop[:, 2:3]], 1)
    spatial = jnp.where(drop[:, 1:2, None], 0, z_align) if self.unet.align_grid else None
    if self.unet.scene_concat:
      if scene is None:
        raise ValueError('unet.scene_concat=True: E needs the goal-scene planes (Condition.scene)')
      scene = jnp.where(drop[:, 2, None, None, None, None], 0.0, scene)   # part of the prompt
    if self.unet.start_concat:
      if start is None:
        raise ValueError('unet.start_concat=True: E needs x_0 (Condition.start)')
      start = jnp.where(drop[:, 1, None, None, None, None], 0.0, start)   # what S reads beside x_i
    return self.unet(x_t, t, layers.to_unit_range(cond_frame), ctx, ctx_mask, direction, drop[:, 0], spatial,
                     scene if self.unet.scene_concat else None, start if self.unet.start_concat else None)

  def __call__(self, x0, xi, x_t, t, direction, tokens, img_ref, mask, bank_images, bank_mask):
    """Touches every part once (used by init)."""
    ptok, pmask = self.encode_prompt(tokens, img_ref, mask, bank_images, bank_mask)
    za = self.align_tokens(x0, xi, ptok, pmask)
    drop = jnp.zeros((x0.shape[0], len(guidance.COND_NAMES)), bool)
    scene = unet.scene_planes(bank_images, bank_mask, prompts.SCENE_BANK_INDEX)
    if self.selector is not None:
      use_frames, use_locate = (model_option(self.cfg, f'selector.{k}') for k in ('frame_tokens', 'locate'))
      both = (self.vision(x0), self.vision(xi)) if use_frames or use_locate else None
      memory = (jnp.zeros(bank_mask.shape + (2,), bool) if model_option(self.cfg, 'selector.memory')
                else None)
      self.select(za, ptok, pmask, bank_images, bank_mask, frames=both if use_frames else None, memory=memory,
                  prompt_ref=img_ref, locate_frames=both if use_locate else None)
    return self.mask_logits(za), self.denoise(x_t, t, xi, za, ptok, pmask, direction, drop, scene,
                                              layers.to_unit_range(x0))


TREES = ('planner', 'policy', 'abstract')   # the parameter trees of Models.init


@dataclasses.dataclass(frozen=True)
class Models:
  cfg: Any
  planner: Planner
  policy: policy.GoalPolicy
  abstract: policy.AbstractPlanner
  schedule: schedules.Schedule
  layout: dict

  # ----- init -----
  def dummy_inputs(self, batch: int = 1):
    c = self.cfg
    v, h, w = len(c.views), c.height, c.width
    img = jnp.zeros((batch, v, h, w, 3), jnp.uint8)
    k = 2
    prompt = Prompt(tokens=jnp.ones((batch, c.prompt_len), jnp.int32),
                    img_ref=jnp.zeros((batch, c.prompt_len), jnp.int32),
                    mask=jnp.ones((batch, c.prompt_len), bool),
                    bank_images=jnp.zeros((batch, k, v, h, w, 3), jnp.uint8),
                    bank_mask=jnp.ones((batch, k), bool))
    return img, prompt

  def init_planner(self, key):
    img, p = self.dummy_inputs()
    x_t = jnp.zeros(img.shape, jnp.float32)
    t = jnp.zeros((1,), jnp.int32)
    return self.planner.init(key, img, img, x_t, t, t, p.tokens, p.img_ref, p.mask, p.bank_images,
                             p.bank_mask)['params']

  def init_policy(self, key):
    img, _ = self.dummy_inputs()
    return self.policy.init(key, img, img)['params']

  def init_abstract(self, key):
    img, p = self.dummy_inputs()
    return self.abstract.init(key, img, p.tokens, p.img_ref, p.mask, p.bank_images, p.bank_mask)['params']

  def init(self, key, trees=TREES):
    """{tree: params} of the trees asked for; each tree's key is the same whichever are asked for.

    One jitted call per tree: eager Flax init runs op by op and took ~60 s on a 2-core CPU for the
    tiny preset, a jitted one compiles in a fraction of that (and only the trees a stage trains)."""
    unknown = set(trees) - set(TREES)
    if unknown:
      raise ValueError(f'unknown parameter trees {sorted(unknown)}; allowed: {TREES}')
    keys = dict(zip(TREES, jax.random.split(key, len(TREES))))
    return {t: jax.jit(getattr(self, f'init_{t}'))(keys[t]) for t in trees}

  # ----- planner -----
  def _apply(self, params, *args, method):
    return self.planner.apply({'params': params}, *args, method=method)

  def encode_prompt(self, params, prompt: Prompt):
    return self._apply(params, prompt.tokens, prompt.img_ref, prompt.mask, prompt.bank_images,
                       prompt.bank_mask, method=Planner.encode_prompt)

  def scene(self, prompt: Prompt):
    """The goal-scene planes E's input takes with unet.scene_concat, else None (not computed)."""
    if not scene_concat_of(self.cfg):
      return None
    return unet.scene_planes(prompt.bank_images, prompt.bank_mask, prompts.SCENE_BANK_INDEX)

  def start(self, x0, prompt: Prompt | None = None):
    """x_0 as the planes E's input takes with unet.start_concat, else None; with
    unet.start_concat_words, zeros in episodes whose prompt has none of those words."""
    if not start_concat_of(self.cfg):
      return None
    planes = layers.to_unit_range(x0)
    words = tuple(model_option(self.cfg, 'unet.start_concat_words'))
    if not words:
      return planes
    if prompt is None:
      raise ValueError('unet.start_concat_words: the planes of x_0 depend on the prompt; pass it')
    shown = jnp.isin(prompt.tokens, jnp.asarray(prompts.word_ids(words))).any(axis=-1)
    chex.assert_shape(shown, (x0.shape[0],))
    return jnp.where(shown[:, None, None, None, None], planes, 0.0)

  def episode_context(self, params, x0, prompt: Prompt) -> EpisodeContext:
    ptok, pmask = self.encode_prompt(params, prompt)
    v0 = self._apply(params, x0, method=Planner.vision_tokens)
    return EpisodeContext(v0=v0, prompt_tokens=ptok, prompt_mask=pmask, scene=self.scene(prompt),
                          start=self.start(x0, prompt))

  def selector_context(self, params, x0, prompt: Prompt) -> EpisodeContext:
    """episode_context plus the bank's pooled V tokens: what the step selector reads from x_0 and the
    prompt alone, computed once per episode instead of at every plan step (select_logits)."""
    ctx = self.episode_context(params, x0, prompt)
    bank = self._apply(params, prompt.bank_images, method=Planner.bank_tokens)
    if not model_option(self.cfg, 'selector.memory'):
      return ctx.replace(bank=bank)
    empty = jnp.zeros(prompt.bank_mask.shape + (2,), bool)
    return ctx.replace(bank=bank, memory=empty, memory_pending=empty, memory_frame=jnp.asarray(x0))

  def condition(self, params, x0, xi, prompt: Prompt | None, context: EpisodeContext | None = None
                ) -> Condition:
    """S's condition; with `context` (episode_context of the same x0 and prompt) x0 and prompt are not
    re-encoded, and the result is the same."""
    if context is None:
      ptok, pmask = self.encode_prompt(params, prompt)
      za = self._apply(params, x0, xi, ptok, pmask, method=Planner.align_tokens)
      scene, start = self.scene(prompt), self.start(x0, prompt)
    else:
      ptok, pmask, scene, start = context.prompt_tokens, context.prompt_mask, context.scene, context.start
      chex.assert_axis_dimension(context.v0, 0, xi.shape[0])
      za = self._apply(params, context.v0, xi, ptok, pmask, method=Planner.align_from_reference)
    return Condition(z_align=za, prompt_tokens=ptok, prompt_mask=pmask, scene=scene, start=start)

  def condition_without_align(self, params, xi, prompt: Prompt | None,
                              context: EpisodeContext | None = None) -> Condition:
    """The condition with S's tokens zeroed (SuSIE-style rows): S is not run. Zeros, not S's output,
    though the UNet masks them out anyway, so the result cannot depend on S."""
    if context is None:
      ptok, pmask = self.encode_prompt(params, prompt)
      scene = self.scene(prompt)
    else:
      ptok, pmask, scene = context.prompt_tokens, context.prompt_mask, context.scene
    c = self.cfg
    h, w = vision.patch_grid(c.height, c.width, c.vision.patch)
    za = jnp.zeros((xi.shape[0], len(c.views) * h * w, c.token_width), layers.compute_dtype(c.dtype))
    start = jnp.zeros(xi.shape, jnp.float32) if start_concat_of(c) else None   # x_0 is S's input
    return Condition(z_align=za, prompt_tokens=ptok, prompt_mask=pmask, scene=scene, start=start)

  def align_apply(self, params, x0, xi, prompt: Prompt):
    return self.condition(params, x0, xi, prompt).z_align

  def has_selector(self) -> bool:
    return bool(model_option(self.cfg, 'selector.depth'))

  def select_logits(self, params, x0, xi, prompt: Prompt, context: EpisodeContext | None = None,
                    through_align: bool = False, memory=None) -> dict:
    """The step selector's {'tokens' [B, Ls, vocab], 'ref' [B, Ls, 1+K]} from S(x_0, x_i, P); with
    `context` (selector_context of the same x0 and prompt) the same, without re-encoding x0, the prompt
    or the bank. memory (bool [B, Kb, 2], selector.memory only): the slots the episode's earlier
    sub-prompts named; by default the context's."""
    cond = self.condition(params, x0, xi, prompt, context)
    bank = None if context is None else context.bank
    if model_option(self.cfg, 'selector.memory'):
      memory = context.memory if memory is None and context is not None else memory
      if memory is None:
        raise ValueError('this step selector reads memory (model config selector.memory): pass memory= '
                         '(selector.memory_before) or a selector_context that carries it')
    else:
      memory = None
    use_frames, use_locate = (model_option(self.cfg, f'selector.{k}') for k in ('frame_tokens', 'locate'))
    both = None
    if use_frames or use_locate:
      v0 = (self._apply(params, x0, method=Planner.vision_tokens) if context is None else context.v0)
      both = (v0, self._apply(params, xi, method=Planner.vision_tokens))
    return self._apply(params, cond.z_align, cond.prompt_tokens, cond.prompt_mask, prompt.bank_images,
                       prompt.bank_mask, through_align, bank, both if use_frames else None, memory,
                       prompt.img_ref if model_option(self.cfg, 'selector.copy_pointer') else None,
                       both if use_locate else None, method=Planner.select)

  def select_subprompt(self, params, x0, xi, prompt: Prompt, context: EpisodeContext | None = None):
    """(tokens, img_ref, mask) [B, Ls]: the sub-prompt the step selector predicts for this step."""
    return selector_lib.decode_subprompt(self.select_logits(params, x0, xi, prompt, context))

  def mask_logits(self, params, z_align):
    return self._apply(params, z_align, method=Planner.mask_logits)

  def unet_apply(self, params, x_t, t, cond_frame, z_align, prompt_tokens, prompt_mask, direction,
                 drop=None, train: bool = False, rng=None, scene=None, start=None):
    b = x_t.shape[0]
    if drop is None:
      if train:
        if rng is None:
          raise ValueError('unet_apply(train=True, drop=None) needs rng for the condition dropout')
        drop = guidance.sample_cond_drop(rng, b, self.cfg.diffusion.cond_dropout)
      else:
        drop = jnp.zeros((b, len(guidance.COND_NAMES)), bool)
    direction = jnp.broadcast_to(jnp.asarray(direction, jnp.int32), (b,))
    return self._apply(params, x_t, t, cond_frame, z_align, prompt_tokens, prompt_mask, direction, drop,
                       scene, start, method=Planner.denoise)

  def unet_cond(self, params, x_t, t, cond_frame, cond: Condition, direction, drop=None, train: bool = False,
                rng=None):
    """unet_apply under a Condition: its tokens and every input plane it carries (scene, x_0), so a
    caller cannot leave one of the concat switches' planes behind."""
    return self.unet_apply(params, x_t, t, cond_frame, cond.z_align, cond.prompt_tokens, cond.prompt_mask,
                           direction, drop, train, rng, scene=cond.scene, start=cond.start)

  def denoiser(self, params, cond: Condition, cond_frame, direction=0):
    """model_fn(x_t, t, drop) for guidance.guided: the conditions tiled to the guided batch size."""
    b = cond_frame.shape[0]

    def fn(x_t, t, drop):
      reps = x_t.shape[0] // b
      tile = lambda a: jnp.concatenate([a] * reps, 0)
      return self.unet_cond(params, x_t, t, tile(cond_frame), jax.tree.map(tile, cond),
                            jnp.full((x_t.shape[0],), direction, jnp.int32), drop)
    return fn

  # ----- policy and baseline -----
  def policy_apply(self, params, obs, subgoal):
    return self.policy.apply({'params': params}, obs, subgoal)

  def abstract_apply(self, params, obs, prompt: Prompt):
    return self.abstract.apply({'params': params}, obs, prompt.tokens, prompt.img_ref, prompt.mask,
                               prompt.bank_images, prompt.bank_mask)

  def decode(self, logits, separation: float = 0.0, avoid=None, retry_radius: float = 0.0,
             push: str | None = None):
    return policy.decode(logits, self.layout, separation, avoid, retry_radius, push)

  def push_target(self, head: str) -> str:
    """What head ('policy' or 'abstract') was trained to output on push tasks: 'block' (the pushed
    block's centre before and after, policy.push_to_block_frame) or 'spatula' (the env's action), which
    configs saved before the key existed mean."""
    return policy.push_target_of(self.cfg[head])

  def policy_loss(self, logits, action, symmetry_order, weight=None):
    return policy.policy_loss(logits, action, symmetry_order, self.layout, weight)


def to_uint8(images):
  """[-1, 1] floats -> u8 [0, 255] (the env's image format)."""
  return jnp.clip(jnp.round((images + 1.0) * 127.5), 0, 255).astype(jnp.uint8)


# Parts with a fast implementation beside the reference one, and the reference: the same parameters and
# the same maths, so a checkpoint may be trained with one and loaded with the other.
REFERENCE_KERNELS = {'vision.stem_impl': 'conv', 'unet.attn_impl': 'xla'}


# Model config keys added after weights were released, and what their absence means: every reader
# goes through model_option, and comparing a saved config with a new one (init_from) fills them in
# first, so weights saved before a switch existed match a config with that switch off.
ABSENT_MEANS = {
    'unet.spatial_align': False, 'unet.attn_pos': False, 'unet.scene_concat': False,
    'unet.start_concat': False, 'unet.start_concat_words': [],
    'prompt.image_grid': [], 'policy.heatmap_width': 0,
    'policy.heatmap_dilations': list(policy.PLAIN_HEATMAP_DILATIONS), 'abstract.spatial': False,
    'abstract.width': 0, 'selector.depth': 0, 'selector.length': 8, 'selector.frame_tokens': False,
    'selector.done_head': False, 'selector.memory': False, 'selector.copy_pointer': False,
    'selector.locate': False,
    **REFERENCE_KERNELS}   # weights saved before the fast kernels ran on these
# Sections added to the model config whole: a config saved before one existed gets it, with what each of
# its keys' absence means (the others are filled only inside the sections a config already has).
ABSENT_SECTIONS = ('selector',)


def with_reference_kernels(cfg):
  """A copy of model config cfg (ConfigDict) that runs every part on its reference implementation:
  on any backend (cuDNN's fused attention needs a GPU even to initialise), and where XLA's ops are
  the whole of the work (train/flops.py counts them)."""
  ref = cfg.copy_and_resolve_references()
  for dotted, value in REFERENCE_KERNELS.items():
    part, key = dotted.split('.')
    ref[part][key] = value
  return ref


def model_option(cfg, dotted: str):
  """The value of an ABSENT_MEANS key ('part.key') in a model config (ConfigDict or dict), or what its
  absence means."""
  part, key = dotted.split('.')
  return (cfg.get(part) or {}).get(key, ABSENT_MEANS[dotted])


def fill_absent(model: dict) -> dict:
  """A model config as a (JSON) dict with every ABSENT_MEANS key it lacks set to what its absence means."""
  out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in model.items()}
  for dotted, value in ABSENT_MEANS.items():
    part, key = dotted.split('.')
    if part in ABSENT_SECTIONS and part not in out:
      out[part] = {}
    if isinstance(out.get(part), dict) and key not in out[part]:
      out[part][key] = value
  return out


def scene_concat_of(cfg) -> bool:
  """cfg.unet.scene_concat; False for configs saved before the key existed."""
  return bool(model_option(cfg, 'unet.scene_concat'))


def start_concat_of(cfg) -> bool:
  """cfg.unet.start_concat; False for configs saved before the key existed."""
  return bool(model_option(cfg, 'unet.start_concat'))


def prompt_image_grid(cfg) -> tuple:
  """cfg.prompt.image_grid as a tuple; () (off) for configs saved before the key existed."""
  return tuple(int(g) for g in model_option(cfg, 'prompt.image_grid'))


def abstract_width(cfg) -> int:
  """The abstract planner's token width: abstract.width, or the planner's token_width when 0 (the
  default, and what configs saved before the key existed mean)."""
  return int(model_option(cfg, 'abstract.width')) or int(cfg.token_width)


def make_models(cfg) -> Models:
  dt = layers.compute_dtype(cfg.dtype)
  nv = len(cfg.views)
  p = cfg.policy
  a = cfg.abstract
  # Configs saved before heatmap_width existed (checkpoint metadata) mean the flattened head.
  heat = int(model_option(cfg, 'policy.heatmap_width'))
  if heat and 'top' not in tuple(cfg.views):
    raise ValueError(f'policy.heatmap_width={heat} needs the top view, model views are {tuple(cfg.views)}')
  pol = policy.GoalPolicy(nv, tuple(p.conv_widths), p.conv_out, p.hidden, p.bins_x, p.bins_y, p.bins_yaw, dt,
                          heatmap_width=heat, heatmap_view=tuple(cfg.views).index('top') if heat else 0,
                          heatmap_dilations=tuple(model_option(cfg, 'policy.heatmap_dilations')))
  # Configs saved before abstract.spatial existed mean the flat head.
  spatial = bool(model_option(cfg, 'abstract.spatial'))
  if spatial and 'top' not in tuple(cfg.views):
    raise ValueError(f'abstract.spatial=True needs the top view, model views are {tuple(cfg.views)}')
  abstract = policy.AbstractPlanner(
      nv, cfg.vocab_size, cfg.prompt_len, abstract_width(cfg), cfg.vision.patch, a.vision_depth, a.prompt_depth,
      a.fusion_depth, cfg.heads, cfg.prompt.max_images, p.hidden, p.bins_x, p.bins_y, p.bins_yaw, dt,
      spatial=spatial, heatmap_view=tuple(cfg.views).index('top') if spatial else 0,
      image_grid=prompt_image_grid(cfg), patch_grid=vision.patch_grid(cfg.height, cfg.width, cfg.vision.patch))
  return Models(cfg=cfg, planner=Planner(cfg), policy=pol, abstract=abstract,
                schedule=schedules.make_schedule(cfg.diffusion.schedule, cfg.diffusion.num_steps),
                layout=policy.bin_layout(p, assets.WORKSPACE_X, assets.WORKSPACE_Y))
