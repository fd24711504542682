"""F: the goal-conditioned policy, and the abstract-planner baseline (VIMA-style), sharing one action head.

Action (envs/tabletop/tasks/base.py): f32 [6] = (x0, y0, yaw0, x1, y1, yaw1); pick-place turns the
object by yaw1 - yaw0; push ignores the yaws.

Head: discretised bins, one categorical per coordinate (logits dict, each f32 [B, n]):
  x0, x1: cfg bins_x (default 50) over assets.WORKSPACE_X; y0, y1: bins_y (100) over WORKSPACE_Y;
  yaw0, yaw1: bins_yaw (36) over [-pi, pi). Bin k covers [lo + k*step, lo + (k+1)*step); decode takes
  each argmax's bin centre, or, with a separation and a head that has joint pick / place maps
  ('xy_maps'), the best pair of cells that far apart.
Yaw symmetry: an object of symmetry order n looks the same after a turn of 2*pi/n, so the yaw target is
spread evenly over the bins of yaw + k*2*pi/n, k < n (soft cross-entropy). Choosing any of these for
yaw0 and independently for yaw1 changes yaw1 - yaw0 by a multiple of the period: the same result.
Order 0 (round, or push primitives where yaws are ignored) gives the yaw terms zero weight.

GoalPolicy(obs, subgoal): obs and subgoal u8 [B, V, H, W, 3], stacked along channels per view (their
difference is what the policy must act on), a strided conv torso shared over views, flattened, an MLP.
AbstractPlanner(obs, prompt): the planner's encoder classes (V, prompt encoder, a fusion transformer)
with a learned readout token, then the same ActionHead; no subgoal images. With `spatial`, pick and
place xy come from the fused top-view patch tokens instead (PatchPointer), yaws from the readout.
"""
from __future__ import annotations

import math

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from cotdiff_jax.nn import layers, prompt as prompt_lib, vision
from envs.tabletop.tasks import constraints

ACTION_KEYS = ('x0', 'y0', 'yaw0', 'x1', 'y1', 'yaw1')
MAX_SYMMETRY = 6  # assets.SYMMETRY_ORDER.max(); orders above it are treated as this
# TopHeatmap's convs before `heatmap_dilations` existed: what a config without that key means.
PLAIN_HEATMAP_DILATIONS = (1, 1, 1)


def bin_layout(cfg_policy, workspace_x, workspace_y):
  """{key: (lo, hi, n)} for every action coordinate."""
  yaw = (-jnp.pi, jnp.pi, cfg_policy.bins_yaw)
  return {'x0': (*workspace_x, cfg_policy.bins_x), 'x1': (*workspace_x, cfg_policy.bins_x),
          'y0': (*workspace_y, cfg_policy.bins_y), 'y1': (*workspace_y, cfg_policy.bins_y),
          'yaw0': yaw, 'yaw1': yaw}


def to_bin(value, lo, hi, n):
  idx = jnp.floor((value - lo) / (hi - lo) * n).astype(jnp.int32)
  return jnp.clip(idx, 0, n - 1)


def bin_centre(idx, lo, hi, n):
  return lo + (idx.astype(jnp.float32) + 0.5) * (hi - lo) / n


def yaw_target(yaw, symmetry_order, n: int):
  """f32 [B, n] soft target over yaw bins: mass spread over all symmetry-equivalent yaws."""
  order = jnp.clip(symmetry_order, 1, MAX_SYMMETRY)
  period = 2 * jnp.pi / order
  target = jnp.zeros(yaw.shape + (n,), jnp.float32)
  for k in range(MAX_SYMMETRY):
    a = layers_wrap(yaw + k * period)
    onehot = jax.nn.one_hot(to_bin(a, -jnp.pi, jnp.pi, n), n)
    target = target + jnp.where((k < order)[..., None], onehot, 0.0)
  return target / target.sum(-1, keepdims=True)


def layers_wrap(a):
  return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


class ActionHead(nn.Module):
  bins_x: int
  bins_y: int
  bins_yaw: int
  hidden: int
  dtype: jnp.dtype = jnp.float32
  xy: bool = True   # False: yaw logits only (xy come from elsewhere; no parameters without gradients)

  @nn.compact
  def __call__(self, feat):
    x = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype)(nn.LayerNorm(dtype=self.dtype)(feat)))
    sizes = {'x0': self.bins_x, 'y0': self.bins_y, 'yaw0': self.bins_yaw,
             'x1': self.bins_x, 'y1': self.bins_y, 'yaw1': self.bins_yaw}
    if not self.xy:
      sizes = {k: n for k, n in sizes.items() if k.startswith('yaw')}
    return {k: nn.Dense(n, dtype=self.dtype, name=k)(x).astype(jnp.float32) for k, n in sizes.items()}


class ConvTorso(nn.Module):
  """[B, H, W, C] f32 -> [B, F] flattened features of a stride-2^len(widths) map (keeps positions)."""
  widths: tuple[int, ...]
  out_channels: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    for w in self.widths:
      x = nn.Conv(w, (3, 3), strides=(2, 2), dtype=self.dtype)(x)
      x = nn.gelu(nn.GroupNorm(min(8, w), dtype=self.dtype)(x))
    x = nn.Conv(self.out_channels, (1, 1), dtype=self.dtype)(x)
    return x.reshape(x.shape[0], -1)


class GoalPolicy(nn.Module):
  num_views: int
  conv_widths: tuple[int, ...]
  conv_out: int
  hidden: int
  bins_x: int
  bins_y: int
  bins_yaw: int
  dtype: jnp.dtype = jnp.float32
  # > 0: pick and place xy come from a full-resolution heatmap of the top view (index heatmap_view) with
  # this many conv channels, instead of the flattened features (see TopHeatmap). 0 = off.
  heatmap_width: int = 0
  heatmap_view: int = 0
  heatmap_dilations: tuple[int, ...] = PLAIN_HEATMAP_DILATIONS

  @nn.compact
  def __call__(self, obs, subgoal):
    chex.assert_equal_shape([obs, subgoal])
    b, v, hh, ww, _ = obs.shape
    chex.assert_equal(v, self.num_views)
    x = jnp.concatenate([layers.to_unit_range(obs), layers.to_unit_range(subgoal)], -1)
    x = x.reshape(b * v, hh, ww, 6).astype(self.dtype)
    f = ConvTorso(tuple(self.conv_widths), self.conv_out, self.dtype)(x).reshape(b, -1)
    f = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype)(f))
    f = f + layers.Mlp(self.hidden, self.hidden, self.dtype)(nn.LayerNorm(dtype=self.dtype)(f))
    out = ActionHead(self.bins_x, self.bins_y, self.bins_yaw, self.hidden, self.dtype,
                     xy=not self.heatmap_width)(f)
    if self.heatmap_width:
      top = x.reshape(b, v, hh, ww, 6)[:, self.heatmap_view]
      out.update(TopHeatmap(self.heatmap_width, self.bins_x, self.bins_y, self.dtype,
                            tuple(self.heatmap_dilations))(top))
    return out


class TopHeatmap(nn.Module):
  """Pick / place xy logits from a stride-1 conv heatmap of the top view, [B, H, W, 6] -> logits dict.

  Why: a flattened-feature head must learn each image position separately and, from a few thousand
  transitions, memorises them (tiny preset: train error ~1 cm, held-out error ~0.3 m, i.e. chance).
  Where an object vanishes (pick) or appears (place) is a local, translation-equivariant question, so a
  fully convolutional map generalises across positions. The top view is orthographic with rows along
  x and columns along y (docs/architecture.md), so the map, resized to bins_x x bins_y, is the joint
  distribution over (x bin, y bin); x and y logits are its log-marginals (logsumexp over the other axis).

  dilations: one 3x3 conv per entry. Three undilated convs see 7 x 7 pixels, less than an object at
  64x128; where the object sits on a textured base (pick_in_order_then_restore) a change of texture then
  looks the same where the object left and where it arrived, and pick and place collapse onto one spot.
  Growing dilations (1, 2, 4, 8: 31 x 31 pixels) let each cell see the object's outline against its base.
  """
  width: int
  bins_x: int
  bins_y: int
  dtype: jnp.dtype = jnp.float32
  dilations: tuple[int, ...] = PLAIN_HEATMAP_DILATIONS

  @nn.compact
  def __call__(self, x):
    chex.assert_rank(x, 4)
    h = jnp.concatenate([x, x[..., 3:] - x[..., :3]], -1)   # the change is what both maps look for
    for d in self.dilations:
      h = nn.gelu(nn.Conv(self.width, (3, 3), kernel_dilation=(d, d), dtype=self.dtype)(h))
    h = nn.Conv(2, (1, 1), dtype=self.dtype)(h).astype(jnp.float32)
    return pick_place_logits(h, self.bins_x, self.bins_y)


def pick_place_logits(heatmap, bins_x: int, bins_y: int):
  """f32 [B, H, W, 2] top-view pick / place score maps -> {'x0', 'y0', 'x1', 'y1'} logits.

  The top view is orthographic with rows along x and columns along y, so each map, resized to
  bins_x x bins_y, is a joint distribution over (x bin, y bin); x and y logits are its log-marginals.
  """
  chex.assert_rank(heatmap, 4)
  chex.assert_axis_dimension(heatmap, 3, 2)
  b = heatmap.shape[0]
  # Half-pixel-centred resize: bin k of n over the workspace has its centre where pixel row/col k of an
  # n-pixel image would, so the bins follow docs/architecture.md's pixel convention at any size.
  h = jax.image.resize(heatmap.astype(jnp.float32), (b, bins_x, bins_y, 2), 'linear')
  out = {}
  for i, (kx, ky) in enumerate((('x0', 'y0'), ('x1', 'y1'))):
    out[kx] = jax.nn.logsumexp(h[..., i], axis=2)
    out[ky] = jax.nn.logsumexp(h[..., i], axis=1)
  out['xy_maps'] = h            # the joint scores, for decoding pick and place together
  return out


def policy_loss(logits, action, symmetry_order, layout, weight=None):
  """Mean over the batch of the summed per-coordinate cross-entropies.

  logits: dict of f32 [B, n]; action f32 [B, 6]; symmetry_order i32 [B] (assets.SYMMETRY_ORDER of the
  moved object; 0 = yaw does not matter); layout from `bin_layout`; weight f32 [B] or None.
  Returns (loss, metrics dict).
  """
  chex.assert_shape(action, (None, 6))
  b = action.shape[0]
  weight = jnp.ones((b,), jnp.float32) if weight is None else weight.astype(jnp.float32)
  yaw_w = (symmetry_order != 0).astype(jnp.float32)
  total, metrics = 0.0, {}
  for i, k in enumerate(ACTION_KEYS):
    lo, hi, n = layout[k]
    logp = jax.nn.log_softmax(logits[k], -1)
    if k.startswith('yaw'):
      target = yaw_target(action[:, i], symmetry_order, n)
      w = weight * yaw_w
    else:
      target = jax.nn.one_hot(to_bin(action[:, i], lo, hi, n), n)
      w = weight
    ce = -(target * logp).sum(-1)
    term = (ce * w).sum() / jnp.maximum(w.sum(), 1.0)
    metrics[f'ce_{k}'] = term
    total = total + term
  metrics['loss'] = total
  return total, metrics


def push_to_block_frame(action):
  """f32 [..., 6] push actions (spatula pose0 -> pose1) -> the block's centre at the start and at the
  goal of the push (constraints.push_action inverted; yaws kept).

  Why: the env aims the plate PUSH_END_BEYOND (3.5 cm) past the goal, so a spatula-frame place map must
  peak on empty table beyond where the subgoal shows the block, and a follow-up nudge of 1 cm must be
  a push of 4.1 cm; F's nudges came out 0.8 to 4.2 cm long and moved nothing (docs/training.md,
  session 15). In the block frame a push's start and end are where the block is in the observation and
  in the subgoal, as a pick-place's pick and place are.
  """
  u, _ = constraints.unit_direction(action[..., 3:5] - action[..., 0:2])
  start = action[..., 0:2] - constraints.PUSH_START_AHEAD * u
  end = action[..., 3:5] - constraints.PUSH_END_BEYOND * u
  return jnp.concatenate([start, action[..., 2:3], end, action[..., 5:6]], -1)


def push_from_block_frame(action):
  """The inverse of push_to_block_frame: block centres -> the env's push action."""
  u, _ = constraints.unit_direction(action[..., 3:5] - action[..., 0:2])
  pose0 = action[..., 0:2] + constraints.PUSH_START_AHEAD * u
  pose1 = action[..., 3:5] + constraints.PUSH_END_BEYOND * u
  return jnp.concatenate([pose0, action[..., 2:3], pose1, action[..., 5:6]], -1)


# Candidate cells per map that separated decoding pairs up (the maps are peaked: F's top cell holds
# 10-90% of the mass on pick_in_order_then_restore).
SEPARATION_CANDIDATES = 64
# A decoded turn (yaw1 - yaw0) at least this large makes an in-place pick-place a rotation, not a no-op
# (L3-combo's rotations are at least 25 degrees), so separation leaves it alone.
SEPARATION_MAX_TURN = math.radians(15.0)


# What a head's pick / place cells mean on a push task (model config policy / abstract push_target).
PUSH_TARGETS = ('spatula', 'block')


def push_target_of(head_cfg) -> str:
  """A head config's (or its saved dict's) push_target; configs saved before the key existed were
  trained on the env's plate poses, 'spatula'."""
  return head_cfg.get('push_target', 'spatula')


def push_cell_separation(travel: float, push: str) -> float:
  """m between a push's start and end cells for the pushed block to travel `travel`: the env's plate
  poses lie PUSH_END_BEYOND - PUSH_START_AHEAD (4.1 cm) further apart than the block's centres."""
  if push not in PUSH_TARGETS:
    raise ValueError(f'push must be one of {PUSH_TARGETS}, got {push!r}')
  if travel <= 0:
    return 0.0
  extra = constraints.PUSH_END_BEYOND - constraints.PUSH_START_AHEAD if push == 'spatula' else 0.0
  return float(travel + extra)


def decode(logits, layout, separation: float = 0.0, avoid=None, retry_radius: float = 0.0,
           push: str | None = None):
  """logits dict -> action f32 [B, 6] (bin centres, action key order).

  separation 0: each coordinate's own argmax. separation > 0 (m; heads with joint maps, 'xy_maps'):
  pick and place cells are chosen together, the most likely pair at least `separation` apart, since a
  pick-place that puts the object back where it took it unturned is a no-op no demonstration contains;
  where the decoded turn is SEPARATION_MAX_TURN or more (a rotation in place) xy stay per coordinate. Why: with
  a source and a target that look alike, F's two maps can both peak on one of them and the closed loop
  repeats that no-op until the step limit (docs/training.md, session 14). Yaws stay per coordinate.

  push: None for a pick-place task; on a push task the frame the head was trained in ('spatula': the
  env's plate poses, 'block': the pushed block's centres, push_to_block_frame). Then `separation` is the
  least distance the pushed block must travel (push_cell_separation turns it into cells), since F's
  stalled pushes were shorter than any the oracle writes and moved nothing (docs/training.md, session
  15; off by default, session 16); yaws, which a push ignores, turn nothing. Block-frame cells are
  decoded into the env's push, and `avoid`'s tried pushes (env actions) are compared in that frame.

  avoid (retry after a stall; heads with joint maps): (pick_xy f32 [B, M, 2], place_xy f32 [B, M, 2],
  mask bool [B, M]), the primitives already tried since the scene last changed. A row with any entry is
  decoded as the best pair whose pick (push start) is at least `retry_radius` from every tried pick and
  whose place (push end) is that far from every tried place, separation still applying where it does.
  Why: every oracle-subgoal failure on pick_in_order_then_restore and all but two on
  sweep_without_exceeding went through a primitive that changed nothing, which the deterministic loop
  then repeated to the step limit (docs/training.md, session 15). Rows without entries are unchanged.
  """
  if push is None:
    return _decode_cells(logits, layout, separation, avoid, retry_radius, turn_rule=True)
  block = push == 'block'
  separation = push_cell_separation(separation, push)
  if block and avoid is not None:
    pick_xy, place_xy, mask = avoid
    tried = push_to_block_frame(jnp.concatenate([pick_xy, jnp.zeros_like(pick_xy[..., :1]), place_xy,
                                                 jnp.zeros_like(place_xy[..., :1])], -1))
    avoid = (tried[..., 0:2], tried[..., 3:5], mask)
  action = _decode_cells(logits, layout, separation, avoid, retry_radius, turn_rule=False)
  return push_from_block_frame(action) if block else action


def _decode_cells(logits, layout, separation, avoid, retry_radius, turn_rule: bool):
  cols = {k: bin_centre(jnp.argmax(logits[k], -1), *layout[k]) for k in ACTION_KEYS}
  maps = logits.get('xy_maps')
  unturned = jnp.abs(layers_wrap(cols['yaw1'] - cols['yaw0'])) < SEPARATION_MAX_TURN
  if not turn_rule:
    unturned = jnp.ones_like(unturned)
  if separation > 0 and maps is not None:
    for k, v in _separated_pick_place(maps, layout, separation).items():
      cols[k] = jnp.where(unturned, v, cols[k])
  if avoid is not None and retry_radius > 0 and maps is not None:
    pick_xy, place_xy, mask = avoid
    chex.assert_equal_shape_prefix((pick_xy, place_xy, mask), 2)
    retrying = mask.any(-1)
    # A rotation in place keeps its pick and place together (no separation), as without a retry.
    apart = _separated_pick_place(maps, layout, separation, avoid, retry_radius)
    together = _separated_pick_place(maps, layout, 0.0, avoid, retry_radius) if separation > 0 else apart
    for k in ('x0', 'y0', 'x1', 'y1'):
      cols[k] = jnp.where(retrying, jnp.where(unturned, apart[k], together[k]), cols[k])
  return jnp.stack([cols[k] for k in ACTION_KEYS], -1)


def _separated_pick_place(maps, layout, separation: float, avoid=None, retry_radius: float = 0.0,
                          k: int = SEPARATION_CANDIDATES):
  """{'x0', 'y0', 'x1', 'y1'} of the best (pick, place) pair of cells at least `separation` apart,
  among each map's top-k cells; the best pair of all when none is that far apart. With `avoid`
  (decode's), pairs whose pick or place lies within retry_radius of a tried one are dropped first,
  unless that drops every pair."""
  b, bx, by, _ = maps.shape
  logp = jax.nn.log_softmax(maps.reshape(b, bx * by, 2).astype(jnp.float32), axis=1)
  k = min(k, bx * by)
  out, cells = {}, []
  for i, (kx, ky) in enumerate((('x0', 'y0'), ('x1', 'y1'))):
    score, idx = jax.lax.top_k(logp[..., i], k)
    xy = jnp.stack([bin_centre(idx // by, *layout[kx]), bin_centre(idx % by, *layout[ky])], -1)
    cells.append((score, xy))
  (sp, p), (sq, q) = cells
  pair = sp[:, :, None] + sq[:, None, :]
  if avoid is not None:
    pick_xy, place_xy, mask = avoid
    near = lambda c, tried: ((jnp.linalg.norm(c[:, :, None] - tried[:, None], axis=-1) < retry_radius)
                             & mask[:, None]).any(-1)                     # [B, k]
    fresh = ~near(p, pick_xy)[:, :, None] & ~near(q, place_xy)[:, None, :]
    pair = jnp.where(fresh.any((1, 2))[:, None, None] & ~fresh, -jnp.inf, pair)
  far = jnp.linalg.norm(p[:, :, None] - q[:, None, :], axis=-1) >= separation
  pair = jnp.where((far & (pair > -jnp.inf)).any((1, 2))[:, None, None] & ~far, -jnp.inf, pair)
  best = jnp.argmax(pair.reshape(b, -1), -1)
  ip, iq = best // k, best % k
  rows = jnp.arange(b)
  out['x0'], out['y0'] = p[rows, ip, 0], p[rows, ip, 1]
  out['x1'], out['y1'] = q[rows, iq, 0], q[rows, iq, 1]
  return out


class AbstractPlanner(nn.Module):
  """(obs, prompt) -> action logits, without subgoal images (the paper's VIMA-style baseline)."""
  num_views: int
  vocab_size: int
  prompt_len: int
  width: int
  patch: int
  vision_depth: int
  prompt_depth: int
  fusion_depth: int
  heads: int
  max_images: int
  hidden: int
  bins_x: int
  bins_y: int
  bins_yaw: int
  dtype: jnp.dtype = jnp.float32
  # True: pick / place xy are pointed at by the fused top-view patch tokens (PatchPointer), as VIMA's
  # action decoder points at object tokens; False: every coordinate from the readout token (the flat
  # head of releases made before this existed, which memorises positions: docs/training.md, session 9).
  spatial: bool = False
  heatmap_view: int = 0
  # (gh, gw): each prompt image also gives gh x gw pooled patch tokens per view (nn/prompt.ImageGrid);
  # () = one pooled token per image only (releases made before prompt.image_grid existed).
  image_grid: tuple = ()
  patch_grid: tuple = ()

  def setup(self):
    self.vision = vision.VisionEncoder(self.width, self.patch, self.vision_depth, self.heads,
                                       self.num_views, self.dtype)
    self.image_pool = prompt_lib.ImagePool(self.width, self.dtype)
    self.prompt = prompt_lib.PromptEncoder(self.vocab_size, self.width, self.prompt_depth, self.heads,
                                           self.prompt_len, self.dtype)
    self.image_grid_enc = (prompt_lib.ImageGrid(self.num_views, self.patch_grid, self.image_grid, self.width,
                                                self.dtype) if self.image_grid else None)
    self.fusion = layers.Fusion(self.fusion_depth, self.heads, self.dtype)
    self.readout = self.param('readout', nn.initializers.normal(0.02), (1, 1, self.width), jnp.float32)
    self.head = ActionHead(self.bins_x, self.bins_y, self.bins_yaw, self.hidden, self.dtype,
                           xy=not self.spatial)
    if self.spatial:
      self.pointer = PatchPointer(self.patch, self.dtype)

  def __call__(self, obs, tokens, img_ref, mask, bank_images, bank_mask):
    p, pmask = encode_prompt(self.vision, self.image_pool, self.prompt, self.max_images,
                             tokens, img_ref, mask, bank_images, bank_mask, self.image_grid_enc)
    vo = self.vision(obs)
    b = obs.shape[0]
    r = jnp.broadcast_to(self.readout, (b, 1, self.width)).astype(vo.dtype)
    x = jnp.concatenate([r, vo, p], 1)
    m = jnp.concatenate([jnp.ones((b, 1 + vo.shape[1]), bool), pmask], 1)
    x = self.fusion(x, m)
    out = self.head(x[:, 0])
    if self.spatial:
      hh, ww = obs.shape[2:4]
      n = (hh // self.patch) * (ww // self.patch)
      top = x[:, 1 + self.heatmap_view * n: 1 + (self.heatmap_view + 1) * n]
      out.update(pick_place_logits(self.pointer(top, hh, ww), self.bins_x, self.bins_y))
    return out


class PatchPointer(nn.Module):
  """Fused patch tokens [B, h*w, D] of one view -> f32 [B, H, W, 2] pick / place score maps.

  Each token scores the patch x patch pixels it covers (a linear map, then a pixel shuffle), so where to
  pick and place is read where the token sits, not memorised per position by a flat layer.
  """
  patch: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens, height: int, width: int):
    p = self.patch
    h, w = height // p, width // p
    chex.assert_shape(tokens, (None, h * w, None))
    b = tokens.shape[0]
    s = nn.Dense(p * p * 2, dtype=self.dtype)(nn.LayerNorm(dtype=self.dtype)(tokens)).astype(jnp.float32)
    s = s.reshape(b, h, w, p, p, 2).transpose(0, 1, 3, 2, 4, 5)
    return s.reshape(b, h * p, w * p, 2)


def encode_prompt(vision_enc, image_pool, prompt_enc, max_images, tokens, img_ref, mask, bank_images,
                  bank_mask, image_grid=None):
  """Batched prompt arrays -> (tokens [B, L', D] with padded positions zero, mask bool [B, L']).

  L' = L, or L + max_images * G with an `image_grid` (nn/prompt.ImageGrid). Shared by planner and baseline."""
  chex.assert_rank([tokens, img_ref, mask], 2)
  chex.assert_rank(bank_images, 6)
  pos, valid, imgs = jax.vmap(prompt_lib.gather_prompt_images, in_axes=(0, 0, 0, 0, 0, None))(
      tokens, img_ref, mask, bank_images, bank_mask, max_images)
  b, m = pos.shape
  patches = vision_enc(imgs.reshape(b * m, *imgs.shape[2:]))
  feat = image_pool(patches).reshape(b, m, -1)
  grid = None if image_grid is None else image_grid(patches).reshape(b, m, -1, feat.shape[-1])
  return prompt_enc(tokens, mask, feat, pos, valid, grid)
