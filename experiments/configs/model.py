"""Model configs: `model_config(preset)` with presets

  'tiny'  CPU tests and smoke training (32x64 images, width 32; trains in minutes on a laptop CPU).
  'gpu'   the DEFAULT planner (alias 'default'): trained on one GPU and evaluated closed-loop on a 2-core
          CPU, so its UNet stays near 1 GFLOP per forward at 64x128 x 2 views and every model stays under
          ~3M parameters (a full train state, ~16 bytes/param, well under 50 MB).

Image size and views must match the env config the data was made with (the training code checks).
`validate_model_config` raises ValueError naming the field and its allowed range.
"""
from __future__ import annotations

import ml_collections

from cotdiff_jax.nn.layers import ATTN_IMPLS
from cotdiff_jax.nn.vision import STEM_IMPLS
from envs.tabletop import prompts

PRESETS = ('tiny', 'gpu', 'default')
CONDITIONS = ('frame', 'align', 'prompt')


def _base() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.views = ('top', 'front')
  c.height, c.width = 64, 128
  c.prompt_len = 32
  c.vocab_size = prompts.vocab_size()
  c.dtype = 'float32'            # compute dtype ('float32' or 'bfloat16'); parameters stay float32
  c.token_width = 96             # D: width of V's tokens, prompt tokens and z_align
  c.heads = 4
  # vision.stem_impl: how V's stem and patchify run, not what they compute ('conv' or 'fused',
  # nn/vision.py); a compute choice like dtype, free to differ between a checkpoint and the run that loads
  # it. An absent key means 'conv'.
  c.vision = ml_collections.ConfigDict(dict(patch=8, depth=1, stem_impl='conv'))
  # prompt.image_grid (gh, gw): each prompt image also enters as gh x gw pooled patch tokens per view,
  # so a scene image tells where objects go; () = one mean-pooled token per image (the releases made
  # before the key existed; an absent key means ()).
  c.prompt = ml_collections.ConfigDict(dict(depth=1, max_images=8, image_grid=()))
  c.align = ml_collections.ConfigDict(dict(fusion_depth=1, progress_depth=1, cross_depth=1))
  c.mask_head = ml_collections.ConfigDict(dict(hidden=96))
  # selector: the step selector on S's tokens (nn/selector.py), which predicts the step's sub-prompt for a
  # sub-prompt-trained E (--method select_subprompt); depth 0 = none (every planner before session 48;
  # an absent section means 0). length: the sub-prompt's tokens, the env's subprompt_len. frame_tokens:
  # the head also reads V's patch tokens of x_0 and x_i (where each object started and stands now);
  # absent means False. done_head: a head that says which bank objects the episode has already moved,
  # trained beside the sub-prompt (train config select.done_weight); absent means False. memory: the head
  # also reads which bank objects the episode's earlier sub-prompts named (taught from the oracle's, carried
  # by the closed loop from its own choices); absent means False. copy_pointer: the object a sub-prompt
  # names may also be copied from the prompt's own image tokens, whose bank slots the prompt states
  # (nn/selector.py); absent means False. locate: each bank object is found in x_0 and x_i by attention
  # over V's patch tokens, and where it stands is added to its token; absent means False.
  c.selector = ml_collections.ConfigDict(dict(depth=0, length=8, frame_tokens=False, done_head=False,
                                              memory=False, copy_pointer=False, locate=False))
  c.unet = ml_collections.ConfigDict(dict(
      base=16, mults=(1, 3, 5, 5), num_res=1, attn_levels=(2, 3), heads=4, frame_concat=True, stem=2,
      # spatial_align: z_align also added on its patch grid at every down level (nn/unet.py); an absent
      # key (configs saved before it existed) means False.
      spatial_align=False,
      # attn_impl: how E's attention runs, not what it computes ('xla', or 'cudnn': jax's fused kernel,
      # GPU and bf16 only; nn/layers.py); free to differ between a checkpoint and the run that loads it.
      attn_impl='xla',
      # attn_pos: E's attention tokens get their pixel's position (nn/unet.py says why); an absent key
      # (configs saved before it existed) means False.
      attn_pos=False,
      # scene_concat: the prompt's goal-scene image (bank index 0; rendered by the same cameras as the
      # observation) joins E's input channels beside x_t and the frame (nn/unet.py says why). On by
      # default since session 20 (tiny rearrange 52.0% against 5.7% without, docs/training.md); False is
      # the paper's E (frame and noise only). An absent key (configs saved before it) means off.
      scene_concat=True,
      # start_concat: x_0 (the episode's first frame) joins E's input after the scene, so the restore
      # half of rearrange_then_restore can read where objects started (nn/unet.py); our addition, like
      # scene_concat. Off by default: at tiny scale it lifts the rearrange family (rearrange_then_restore
      # 15.7% against 2.0%, session 21) but halves the reasoning family (6.5% against 13.8%, session 22;
      # docs/training.md). An absent key (configs saved before it) means off.
      start_concat=False,
      # start_concat_words: with start_concat, E sees x_0 only in episodes whose prompt has one of these
      # words (elsewhere its x_0 planes are zeros); () = always. ('restore',) shows x_0 to the two
      # restore tasks only: at the gpu preset, x_0 shown to every task traded plain rearrange (-24
      # points) for rearrange_then_restore (+21), since E drew restore pictures for prompts that ask for
      # none (session 32, docs/results.md). A rule on the prompt's words, not a learned one.
      start_concat_words=()))
  c.diffusion = ml_collections.ConfigDict(dict(
      # E denoises the change from the conditioning frame, not the frame, and predicts that change (x0)
      # directly: it is ~0 wherever nothing moves, so the untrained model already copies x_i and training
      # only adds the move (cotdiff_jax/diffusion/targets.py; the overfit check in docs/training.md).
      schedule='cosine', num_steps=1000, prediction='x0', bidirectional=True, residual=True,
      # Condition dropout for classifier-free guidance: independent drop probability per condition,
      # plus 'all' (every condition at once, the unconditional branch).
      cond_dropout=ml_collections.ConfigDict(dict(frame=0.0, align=0.05, prompt=0.05, all=0.1)),
      # Guidance: nested drop levels (most dropped first, last = none) and one weight per step between
      # levels (see cotdiff_jax/diffusion/guidance.py). All weights 1 = no guidance.
      guidance_levels=(('frame', 'align', 'prompt'), ('align', 'prompt'), ()),
      guidance_weights=(1.0, 2.0),
      sample_steps=15, eta=0.0, clip_x0=True,
  ))
  # policy.heatmap_width > 0 takes pick/place xy from a stride-1 top-view heatmap of this width
  # (nn/policy.TopHeatmap; one bin per top-view pixel), 0 from the flattened features (which memorise
  # positions: docs/training.md). An absent key (configs saved before it existed) means 0.
  c.policy = ml_collections.ConfigDict(dict(
      conv_widths=(32, 64, 64, 64), conv_out=16, hidden=256, bins_x=64, bins_y=128, bins_yaw=36,
      # Dilations 1, 2, 4, 8 see 31 x 31 pixels, more than an object at 64x128: with three plain convs
      # (7 x 7) pick and place collapsed onto one spot on textured bases (docs/training.md, session 8).
      heatmap_width=32, heatmap_dilations=(1, 2, 4, 8),
      # Push tasks' pick / place targets: 'block' = the pushed block's centre before and after, which the
      # observation and the subgoal show; 'spatula' = the env's plate poses (nn/policy.push_to_block_frame
      # says why). An absent key (configs saved before it existed) means 'spatula'.
      push_target='block'))
  # abstract.spatial: pick / place xy pointed at by the fused top-view patch tokens (nn/policy.PatchPointer)
  # rather than read from the readout token, which memorises positions (tiny A/B, docs/training.md,
  # session 9: 0.0% -> 3.5%). An absent key (configs saved before it existed) means False.
  # abstract.width: its token width, 0 = token_width (the planner's); a wider one matches the baseline's
  # parameter count to cotdiff's planner + policy (issue 5's comparable counts).
  c.abstract = ml_collections.ConfigDict(dict(vision_depth=1, prompt_depth=2, fusion_depth=3, spatial=True,
                                              push_target='block', width=0))
  return c


def model_config(preset: str = 'gpu') -> ml_collections.ConfigDict:
  if preset not in PRESETS:
    raise ValueError(f'model preset must be one of {PRESETS}, got {preset!r}')
  c = _base()
  c.preset = 'gpu' if preset == 'default' else preset
  if c.preset == 'tiny':
    c.height, c.width = 32, 64
    c.token_width = 32
    c.heads = 2
    c.vision.update(patch=8, depth=1)
    c.prompt.update(depth=1, max_images=4)
    c.align.update(fusion_depth=1, progress_depth=1, cross_depth=1)
    c.mask_head.hidden = 32
    c.unet.update(base=16, mults=(1, 2), num_res=1, attn_levels=(1,), heads=2, stem=2)
    c.diffusion.update(num_steps=100, sample_steps=8)
    # Heatmap pick/place head with one bin per pixel: the flattened head memorises the quickstart's
    # ~150 transitions (held-out pick error ~0.4 m, 0% oracle_subgoal success); this one reaches
    # ~80% one-object oracle_subgoal success from the same data and steps (docs/training.md).
    c.policy.update(conv_widths=(16, 32, 32), conv_out=8, hidden=64, bins_x=32, bins_y=64)
    c.policy.heatmap_width = 16
    c.policy.heatmap_dilations = (1, 1, 1)  # objects are 3-5 pixels here; 7 x 7 already covers them
    c.abstract.update(vision_depth=1, prompt_depth=1, fusion_depth=1)
  validate_model_config(c)
  return c


def validate_for_backend(c: ml_collections.ConfigDict, backend: str) -> None:
  """Raises ValueError where a kernel choice cannot run on `backend` (jax.default_backend()): the check
  a training run makes before any work, since the config alone is valid on every machine."""
  if c.unet.get('attn_impl', 'xla') == 'cudnn' and backend != 'gpu':
    raise ValueError(f"model config: unet.attn_impl='cudnn' is invalid on backend {backend!r}; allowed: "
                     "'xla' (pass --config.model.unet.attn_impl=xla: the same model and parameters; "
                     "cuDNN's fused kernel needs an NVIDIA GPU)")


def validate_model_config(c: ml_collections.ConfigDict) -> None:
  """Raises ValueError naming the field and its allowed range."""
  def bad(field, value, allowed):
    raise ValueError(f'model config: {field}={value!r} is invalid; allowed: {allowed}')

  views = tuple(c.views)
  if not views or any(v not in ('top', 'front') for v in views) or len(set(views)) != len(views):
    bad('views', views, "a non-empty subset of ('top', 'front') without repeats")
  if c.dtype not in ('float32', 'bfloat16'):
    bad('dtype', c.dtype, "'float32' or 'bfloat16'")
  if not 8 <= c.prompt_len <= 128:
    bad('prompt_len', c.prompt_len, '[8, 128]')
  if c.vocab_size < 3:
    bad('vocab_size', c.vocab_size, '>= 3 (<pad>, <img>, <unk> first)')
  if not 1 <= c.heads <= 32 or c.token_width % c.heads:
    bad('heads', c.heads, f'[1, 32] dividing token_width={c.token_width}')
  if not 16 <= c.token_width <= 1024:
    bad('token_width', c.token_width, '[16, 1024]')
  attn_impl = c.unet.get('attn_impl', 'xla')
  if attn_impl not in ATTN_IMPLS:
    bad('unet.attn_impl', attn_impl, ' or '.join(map(repr, ATTN_IMPLS)))
  if attn_impl == 'cudnn' and c.dtype != 'bfloat16':
    bad('unet.attn_impl', attn_impl, "'xla' unless dtype='bfloat16' (cuDNN's fused kernel is bf16 only)")
  if c.vision.get('stem_impl', 'conv') not in STEM_IMPLS:
    bad('vision.stem_impl', c.vision.stem_impl, ' or '.join(map(repr, STEM_IMPLS)))
  p = c.vision.patch
  if p not in (2, 4, 8, 16):
    bad('vision.patch', p, '2, 4, 8 or 16')
  for f in ('height', 'width'):
    if not 16 <= c[f] <= 512 or c[f] % p:
      bad(f, c[f], f'[16, 512], a multiple of vision.patch={p}')
  for f, lo, hi in (('vision.depth', 0, 8), ('prompt.depth', 0, 8), ('align.fusion_depth', 1, 8),
                    ('align.progress_depth', 1, 8), ('align.cross_depth', 1, 4),
                    ('abstract.vision_depth', 0, 8), ('abstract.prompt_depth', 0, 8),
                    ('abstract.fusion_depth', 1, 12)):
    group, name = f.split('.')
    if not lo <= c[group][name] <= hi:
      bad(f, c[group][name], f'[{lo}, {hi}]')
  sel = c.get('selector') or {}
  if not isinstance(sel.get('depth', 0), int) or not 0 <= sel.get('depth', 0) <= 4:
    bad('selector.depth', sel.get('depth'), 'an integer in [0, 4] (0 = no step selector)')
  if not isinstance(sel.get('length', 8), int) or not 4 <= sel.get('length', 8) <= 32:
    bad('selector.length', sel.get('length'), "an integer in [4, 32] (the env's subprompt_len)")
  for flag in ('frame_tokens', 'done_head', 'memory', 'copy_pointer', 'locate'):
    if not isinstance(sel.get(flag, False), bool):
      bad(f'selector.{flag}', sel.get(flag), 'True or False')
  aw = c.abstract.get('width', 0)
  if not isinstance(aw, int) or not (aw == 0 or 16 <= aw <= 1024) or (aw and aw % c.heads):
    bad('abstract.width', aw, f'0 (= token_width) or [16, 1024] divisible by heads={c.heads}')
  if not isinstance(c.abstract.get('spatial', False), bool):
    bad('abstract.spatial', c.abstract.spatial, 'True or False')
  if c.abstract.get('spatial', False) and 'top' not in views:
    bad('abstract.spatial', True, "False unless views include 'top'")
  grid = tuple(c.prompt.get('image_grid', ()))
  ph, pw = c.height // p, c.width // p
  if grid and (len(grid) != 2 or any(not isinstance(g, int) or g < 1 for g in grid)
               or ph % grid[0] or pw % grid[1]):
    bad('prompt.image_grid', grid, f'() or (gh, gw) with gh dividing {ph} and gw dividing {pw} '
        f'(the patch grid of {c.height}x{c.width} at patch {p})')
  if not 1 <= c.prompt.max_images <= c.prompt_len:
    bad('prompt.max_images', c.prompt.max_images, f'[1, prompt_len={c.prompt_len}]')
  u = c.unet
  mults = tuple(u.mults)
  if not 1 <= len(mults) <= 5 or any(m < 1 for m in mults):
    bad('unet.mults', mults, '1 to 5 positive multipliers')
  if u.stem not in (1, 2, 4):
    bad('unet.stem', u.stem, '1, 2 or 4')
  down = u.stem * 2 ** (len(mults) - 1)
  for f in ('height', 'width'):
    if c[f] % down:
      bad(f, c[f], f'a multiple of unet.stem * 2**(len(mults)-1) = {down}')
  if not 8 <= u.base <= 512:
    bad('unet.base', u.base, '[8, 512]')
  if any(lvl not in range(len(mults)) for lvl in u.attn_levels):
    bad('unet.attn_levels', tuple(u.attn_levels), f'level indices in [0, {len(mults) - 1}]')
  if any((u.base * m) % u.heads for m in mults):
    bad('unet.heads', u.heads, f'dividing every level width {[u.base * m for m in mults]}')
  if not 1 <= u.num_res <= 4:
    bad('unet.num_res', u.num_res, '[1, 4]')
  if not isinstance(u.get('spatial_align', False), bool):
    bad('unet.spatial_align', u.spatial_align, 'True or False')
  if not isinstance(u.get('attn_pos', False), bool):
    bad('unet.attn_pos', u.attn_pos, 'True or False')
  if not isinstance(u.get('scene_concat', False), bool):
    bad('unet.scene_concat', u.scene_concat, 'True or False')
  if not isinstance(u.get('start_concat', False), bool):
    bad('unet.start_concat', u.start_concat, 'True or False')
  words, vocab = u.get('start_concat_words', ()), set(prompts.vocabulary())
  if not isinstance(words, (tuple, list)) or not all(isinstance(w, str) and w.lower() in vocab for w in words):
    bad('unet.start_concat_words', words, 'a tuple of words of envs/tabletop/vocab.txt, () for always')
  if not isinstance(u.frame_concat, bool):
    bad('unet.frame_concat', u.frame_concat, 'True or False')
  d = c.diffusion
  if d.get('residual', False) and not u.frame_concat:
    bad('diffusion.residual', True, 'False when unet.frame_concat=False (the sample is added to the frame '
        'E sees; the frame-concat ablation diffuses whole frames)')
  if d.schedule not in ('linear', 'cosine'):
    bad('diffusion.schedule', d.schedule, "'linear' or 'cosine'")
  if d.prediction not in ('eps', 'v', 'x0'):
    bad('diffusion.prediction', d.prediction, "'eps', 'v' or 'x0'")
  if not 10 <= d.num_steps <= 4000:
    bad('diffusion.num_steps', d.num_steps, '[10, 4000]')
  if not 1 <= d.sample_steps <= d.num_steps:
    bad('diffusion.sample_steps', d.sample_steps, f'[1, num_steps={d.num_steps}]')
  if not 0.0 <= d.eta <= 1.0:
    bad('diffusion.eta', d.eta, '[0, 1]')
  for k, v in d.cond_dropout.items():
    if k not in CONDITIONS + ('all',):
      bad(f'diffusion.cond_dropout.{k}', v, f'keys in {CONDITIONS + ("all",)}')
    if not 0.0 <= v <= 1.0:
      bad(f'diffusion.cond_dropout.{k}', v, '[0, 1]')
  levels = tuple(tuple(l) for l in d.guidance_levels)
  if (len(levels) < 1 or levels[-1] or any(n not in CONDITIONS for l in levels for n in l)):
    bad('diffusion.guidance_levels', levels, f'levels of names from {CONDITIONS}, the last one empty')
  if len(tuple(d.guidance_weights)) != len(levels) - 1:
    bad('diffusion.guidance_weights', tuple(d.guidance_weights), f'{len(levels) - 1} weights')
  pol = c.policy
  for f, lo, hi in (('bins_x', 2, 512), ('bins_y', 2, 512), ('bins_yaw', 4, 360)):
    if not lo <= pol[f] <= hi:
      bad(f'policy.{f}', pol[f], f'[{lo}, {hi}]')
  if not 0 <= pol.get('heatmap_width', 0) <= 256:
    bad('policy.heatmap_width', pol.heatmap_width, '[0, 256] (0 = off)')
  dil = tuple(pol.get('heatmap_dilations', (1, 1, 1)))
  if not 1 <= len(dil) <= 8 or any(not isinstance(d, int) or not 1 <= d <= 32 for d in dil):
    bad('policy.heatmap_dilations', dil, '1 to 8 integers in [1, 32], one 3x3 conv each')
  if pol.get('heatmap_width', 0) and 'top' not in views:
    bad('policy.heatmap_width', pol.heatmap_width, "0 unless 'top' is among the views")
  from cotdiff_jax.nn.policy import PUSH_TARGETS, push_target_of
  for head in ('policy', 'abstract'):
    if push_target_of(c[head]) not in PUSH_TARGETS:
      bad(f'{head}.push_target', c[head].push_target, PUSH_TARGETS)
  if c.height % 2 ** len(pol.conv_widths) or c.width % 2 ** len(pol.conv_widths):
    bad('policy.conv_widths', tuple(pol.conv_widths), 'as many stride-2 convs as the image size allows')
