"""The constraints family: 'sweep_without_exceeding' and 'sweep_without_touching' (spatula pushes).

Slots (Kp = 6, Kf = 2): 0..2 target blocks, 3..5 distractor blocks (both 'small_block' cubes, the first N
of each group active), 6 the three-sided rectangle (open side at its local +x, facing the blocks), 7 the
line. Fixtures have yaw 0; body frames are footprint centres.

Sampling (VIMA-Bench): N = 1 / 2 / 3 targets (p = 0.5 / 0.25 / 0.25) of one texture in one region in
front of the rectangle (x in [0.59, 0.71], on the -y or +y side at random), N distractors of another
texture in the mirrored region. det is uniform over {any, one, two, three, all} restricted to values
<= N; the target count is 1 for any / one, 2, 3, or N for all. Block centres keep 0.07 m apart.
  exceeding: rectangle 0.2 x 0.2 at (0.41, 0); a line across its inside (length = inner width, 0.01
    wide) at x = 0.41 + U(-0.05, 0.02) (VIMA's constraint_range 0.25..0.6 of the depth).
  touching: rectangle 0.172 x 0.3 at (0.39, 0); line 0.1875 x 0.04 just outside the open side.
Levels: the family has one pickable shape and no held-out one, so L3-object uses the held-out
(shape, texture) pairings like L2 (for blocks, rectangle and line); L3-combo equals L1 (no stack or
rotate exists for pushed cubes).

Semantics, and where they depart from the facts file / VIMA-Bench:
- exceeding: the facts file's wording (zone between the line and the closed end) is self-contradictory:
  blocks enter through the open side. VIMA-Bench's code puts the zone between the line and the OPEN
  side (top_x = line's +x edge, bottom_x = base_x + depth / 2), and fails on a swept block touching
  the line. Here: zone = the rectangle's inside (between its side walls) from the line's open-side
  edge to the open side; "exceeding" = any block's footprint overlapping the line or the inside
  beyond it (checked at every physics step and at the keyframe).
- touching: zone = the rectangle's inside; the line must never be overlapped by any block's
  footprint (every physics step). VIMA counts only swept blocks for both line rules; a distractor on
  the line counts here too (the oracle never moves distractors).
- success: exactly the target count of target blocks wholly inside the zone, no failure. VIMA adds up
  goals as they are first met (a block pushed in and later out still counts); here the count is of
  the current state. Failures, in this priority: out_of_workspace; constraint_crossed (exceeding) /
  constraint_touched (touching); distractor_in_goal (any part of a distractor in the zone, at any
  physics step); too_many_in_zone (more target blocks wholly inside than asked).
- walls and line do not collide (fixtures are drawn only), so the touching oracle takes VIMA's
  route: out of the line's shadow sideways, along a lane beside the rectangle, then sideways over the
  side wall into the rectangle (up to 3 pushes per block).

Oracle (reactive, from ObjState only): candidates are (pending target block, free slot) pairs with
the block's next hop; a hop is "clean" when neither the plate's swept box nor the block's track comes
within CLEAR_MARGIN of another block (nor, for the track, of the line). Best: clean, then the most
advanced route phase, then slots far from the blocks' side first (so later pushes never sweep over
placed blocks), then the shortest push. Exceeding plans to the end instead (one hop per target, the
later hops predicted kinematically): the first hop of the plan whose worst hop keeps the most
clearance; a block that stopped at a slot but not wholly inside may be pushed on into that slot; the
slot row keeps ROW_FRONT_MARGIN from the open side, away from the line.
"""
from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base, common

KP = config.FAMILY_SLOTS['constraints']['pickable']
KF = config.FAMILY_SLOTS['constraints']['fixture']
K = KP + KF
RECT_SLOT, LINE_SLOT = KP, KP + 1
MAX_TARGETS = 3
TARGET_SLOTS = np.arange(KP) < MAX_TARGETS

S = assets.SMALL_BLOCK_SIDE
HALF = 0.5 * S
HALF_DIAG = float(np.sqrt(2.0) * HALF)        # the cube's footprint reach at any yaw
PUSH_GAP = 0.005                              # plate face starts this far behind a block at any yaw
CLEAR_MARGIN = 0.01                           # oracle: other blocks keep this far from a push
LINE_MARGIN = 0.015                           # oracle: a track keeps this far from the line
ROW_FRONT_MARGIN = 0.01                       # exceeding oracle: slot footprints keep this far inside the open side
SPACING_RADIUS = 0.04                         # sampled block centres keep 2x this apart
FREE_RADIUS = 0.04                            # a slot with a block centre this close is taken

_RECT = assets.FIXTURE_DIMS['three_sided_rectangle']
_LINE = assets.FIXTURE_DIMS['line']
WALL = _RECT['wall_width']
REGION_X = (0.55, 0.72)
REGION_Y = (0.06, 0.28)                       # |y| range of the two block regions (mirrored)
DET_WORDS = ('any', 'one', 'two', 'three', 'all')
_DET_VALUE = np.array([1, 1, 2, 3, 0], np.int32)   # 0: all
_NUM_P = np.array([0.5, 0.25, 0.25])

# Route phases of a hop (touching; exceeding only uses INTO).
INTO, OUT_OF_SHADOW, TO_LANE = 0, 1, 2
_PHASE_RANK = np.array([2, 0, 1], np.int32)   # prefer finishing blocks already under way
SUBPROMPTS = ('push {obj} into {bounds} .', 'push {obj} {word:dir} of {constraint} .',
              'push {obj} {word:dir} of {bounds} .')


@dataclasses.dataclass(frozen=True)
class Layout:
  rect_xy: tuple[float, float]
  rect_scale: tuple[float, float]      # (depth, width) scale of the unit rectangle
  line_length: float
  line_width: float
  line_dx: tuple[float, float]         # line centre x - rect centre x, sampled uniformly
  slot_dy: float                       # lateral spacing of the goal slots
  lane_y: float                        # touching: |y| of the lane beside the rectangle
  shadow: float                        # touching: |y| below which a block's -x path meets the line


_EX_W = _RECT['width']
EXCEEDING = Layout(rect_xy=(0.41, 0.0), rect_scale=(1.0, 1.0), line_length=_EX_W - 2 * WALL,
                   line_width=_LINE['width'], line_dx=(-0.05, 0.02), slot_dy=0.055, lane_y=0.0,
                   shadow=0.0)
_TO_D, _TO_W, _TO_LL, _TO_LW = 0.172, 0.3, 0.1875, 0.04
TOUCHING = Layout(rect_xy=(0.39, 0.0), rect_scale=(_TO_D / _RECT['depth'], _TO_W / _RECT['width']),
                  line_length=_TO_LL, line_width=_TO_LW,
                  line_dx=(0.5 * _TO_D + 0.5 * _TO_LW,) * 2, slot_dy=0.09, lane_y=0.2,
                  shadow=0.5 * _TO_LL + HALF_DIAG + 0.02)


def allowed_textures(level: str) -> np.ndarray:
  """bool [3, T]: textures for (rectangle, line, block) at `level` (pairing rule of assets)."""
  if level not in assets.LEVELS:
    raise ValueError(f'level must be one of {assets.LEVELS}, got {level!r}')
  held = assets.heldout_pairings()
  rows = held[[assets.SHAPE_INDEX[n] for n in ('three_sided_rectangle', 'line', 'small_block')]]
  return rows if level in ('L2', 'L3-object') else ~rows


# ---- footprint geometry (boxes are f32 [5] = cx, cy, yaw, hx, hy) -------------------------------------
def _in_box_frame(box, xy, yaw):
  d = xy - box[:2]
  c, s = jnp.cos(box[2]), jnp.sin(box[2])
  return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1), yaw - box[2]


def footprint_overlaps(box, xy, yaw):
  """bool [...]: a cube's footprint and the box overlap (separating axis test, 4 axes)."""
  p, t = _in_box_frame(box, xy, yaw)
  c, s = jnp.abs(jnp.cos(t)), jnp.abs(jnp.sin(t))
  reach = HALF * (c + s)
  pc = p[..., 0] * jnp.cos(t) + p[..., 1] * jnp.sin(t)
  ps = -p[..., 0] * jnp.sin(t) + p[..., 1] * jnp.cos(t)
  return ((jnp.abs(p[..., 0]) < box[3] + reach) & (jnp.abs(p[..., 1]) < box[4] + reach) &
          (jnp.abs(pc) < HALF + box[3] * c + box[4] * s) & (jnp.abs(ps) < HALF + box[3] * s + box[4] * c))


def footprint_inside(box, xy, yaw):
  """bool [...]: a cube's footprint lies wholly inside the box."""
  p, t = _in_box_frame(box, xy, yaw)
  reach = HALF * (jnp.abs(jnp.cos(t)) + jnp.abs(jnp.sin(t)))
  return (jnp.abs(p[..., 0]) + reach <= box[3]) & (jnp.abs(p[..., 1]) + reach <= box[4])


def _box(x0, x1, y0, y1):
  return jnp.stack([0.5 * (x0 + x1), 0.5 * (y0 + y1), jnp.zeros_like(x0), 0.5 * (x1 - x0),
                    0.5 * (y1 - y0)]).astype(jnp.float32)


_NO_BOX = np.array([0.0, 0.0, 0.0, -1.0, -1.0], np.float32)   # overlaps nothing


def _box_points(box, step=0.01):
  """f32 [P, 2] points on a box's boundary, at most `step` apart (static count)."""
  n = 24
  t = np.linspace(-1.0, 1.0, n)
  ex = np.concatenate([t, t, -np.ones(n), np.ones(n)])
  ey = np.concatenate([-np.ones(n), np.ones(n), t, t])
  return box[:2] + jnp.stack([ex * box[3], ey * box[4]], -1)


def _region(side):
  """[xmin, xmax, ymin, ymax] of the block region on the given side (sign of y)."""
  y0 = jnp.where(side > 0, REGION_Y[0], -REGION_Y[1])
  y1 = jnp.where(side > 0, REGION_Y[1], -REGION_Y[0])
  return jnp.stack([jnp.float32(REGION_X[0]), jnp.float32(REGION_X[1]), y0, y1]).astype(jnp.float32)


def _place_group(key, region, active, tries: int):
  """Centres for a group of cubes, SPACING_RADIUS apart, `tries` candidates each (fixed budget).

  A loop over the group (one compiled body, unlike common.sample_placements' unrolled one); only
  active cubes count toward failure and tries. Returns (xy [n, 2], failed bool [], tries_used i32 []).
  """
  n = active.shape[0]
  u = jax.random.uniform(key, (n, tries, 2))
  cand = jnp.stack([region[0] + u[..., 0] * (region[1] - region[0]),
                    region[2] + u[..., 1] * (region[3] - region[2])], -1)

  def body(k, carry):
    xy, failed, used = carry
    d = jnp.linalg.norm(cand[k][:, None, :] - xy[None], axis=-1)
    valid = jnp.all((d >= 2 * SPACING_RADIUS) | (jnp.arange(n) >= k)[None], axis=1)
    first, any_valid = jnp.argmax(valid), valid.any()
    xy = xy.at[k].set(cand[k, jnp.where(any_valid, first, tries - 1)])
    failed = failed | (~any_valid & active[k])
    used = used + jnp.where(active[k], jnp.where(any_valid, first + 1, tries), 0)
    return xy, failed, used

  return jax.lax.fori_loop(0, n, body, (jnp.zeros((n, 2), jnp.float32), jnp.bool_(False), jnp.int32(0)))


# ---- the spatula --------------------------------------------------------------------------------------
def unit_direction(d):
  """(unit vectors f32 [..., 2], lengths [...]) of xy offsets d [..., 2]; a zero offset points to -x,
  towards the rectangle (the blocks start at larger x)."""
  n = jnp.linalg.norm(d, axis=-1)
  u = jnp.where((n > 1e-6)[..., None], d / jnp.maximum(n, 1e-6)[..., None], jnp.array([-1.0, 0.0], d.dtype))
  return u, n


# pose0 = block + PUSH_START_AHEAD * u and pose1 = goal + PUSH_END_BEYOND * u (u = unit push direction):
# the plate face starts HALF_DIAG + PUSH_GAP behind the block (clear of it at any yaw) and stops half a
# side short of the goal, so the block, flush against the face, ends centred on the goal.
PUSH_START_AHEAD = assets.SPATULA['start_back'] - HALF_DIAG - PUSH_GAP
PUSH_END_BEYOND = assets.SPATULA['stop_short'] - HALF


def push_action(block_xy, goal_xy):
  """f32 [6]: a push that moves a cube's centre from block_xy to goal_xy (straight line)."""
  u, _ = unit_direction(goal_xy - block_xy)
  pose0 = block_xy + PUSH_START_AHEAD * u
  pose1 = goal_xy + PUSH_END_BEYOND * u
  z = jnp.zeros((1,), jnp.float32)
  return jnp.concatenate([pose0, z, pose1, z]).astype(jnp.float32)


def _face_path(action):
  """(face start xy, unit direction, travel length) of the plate face for an action."""
  sp = assets.SPATULA
  u, n = unit_direction(action[3:5] - action[:2])
  return action[:2] - sp['start_back'] * u, u, jnp.maximum(n + sp['start_back'] - sp['stop_short'], 0.0)


def kinematic_push(obj: base.ObjState, action, active, substeps: int = 16):
  """Quasi-static push of the cubes (tests and planning; the lead compares it with physics).

  Cubes whose footprint the plate's swept area hits end just in front of the face (flush, turned to
  the push direction mod 90 deg), keeping their lateral offset; a cube hit by a carried cube is carried
  in front of it. Returns (final ObjState, pos path f32 [substeps, Kp, 3], yaw path [substeps, Kp]),
  the path interpolated linearly so that the monitor can be run along it.
  """
  f0, u, length = _face_path(action)
  nrm = jnp.array([-u[1], u[0]])
  rel = obj.pos[:, :2] - f0
  a, lat = rel @ u, rel @ nrm
  theta = jnp.arctan2(u[1], u[0])
  t = obj.yaw - theta
  reach = HALF * (jnp.abs(jnp.cos(t)) + jnp.abs(jnp.sin(t)))
  half_w = 0.5 * assets.SPATULA['width']
  hit = (active & (jnp.abs(lat) < half_w + reach) & (a - reach < length) &
         (a + reach > -assets.SPATULA['thickness']) & (length > 0))
  final_a = jnp.where(hit, jnp.maximum(a, length + HALF), a)
  # Moving cubes push what lies ahead of them, in a chain (three rounds cover the family's cubes).
  for _ in range(3):
    moving = final_a > a + 1e-6
    ahead = (active[None, :] & moving[:, None] &
             (jnp.abs(lat[None, :] - lat[:, None]) < HALF + reach[None, :]) &
             (a[None, :] > a[:, None]) & (a[None, :] - reach[None, :] < final_a[:, None] + HALF))
    push_to = jnp.max(jnp.where(ahead, final_a[:, None] + S, -jnp.inf), axis=0)
    final_a = jnp.maximum(final_a, push_to)
  moved = final_a > a + 1e-6
  new_xy = obj.pos[:, :2] + (final_a - a)[:, None] * u[None, :]
  aligned = obj.yaw - base.wrap_angle(4.0 * (obj.yaw - theta)) / 4.0   # nearest flush yaw
  new_yaw = jnp.where(moved, base.wrap_angle(aligned), obj.yaw)
  pos = obj.pos.at[:, :2].set(new_xy)
  w = (jnp.arange(substeps, dtype=jnp.float32) + 1.0) / substeps
  path = obj.pos[None] + w[:, None, None] * (pos - obj.pos)[None]
  yaw_path = jnp.where(moved[None], new_yaw[None], obj.yaw[None]) * jnp.ones((substeps, 1))
  return base.ObjState(pos=pos, yaw=new_yaw, quat=base.yaw_quat(new_yaw)), path, yaw_path


def _box_dist(a, l, a0, a1, hl):
  da = jnp.maximum(jnp.maximum(a0 - a, a - a1), 0.0)
  dl = jnp.maximum(jnp.abs(l) - hl, 0.0)
  return jnp.sqrt(da * da + dl * dl)


def push_clearance(block_xy, goal_xy, pts, pts_on, plate: bool = True):
  """Smallest distance from the points to the push's swept areas (plate and block track)."""
  u, length = unit_direction(goal_xy - block_xy)
  rel = pts - block_xy
  a, l = rel @ u, rel @ jnp.array([-u[1], u[0]])
  # The block's track as a capsule (a turning cube sweeps a disk of radius HALF_DIAG).
  track = _box_dist(a, l, 0.0, length, 0.0) - HALF_DIAG
  if plate:
    back = HALF_DIAG + PUSH_GAP + assets.SPATULA['thickness']
    track = jnp.minimum(track, _box_dist(a, l, -back, length - HALF, 0.5 * assets.SPATULA['width']))
  return jnp.min(jnp.where(pts_on, track, jnp.inf))


# ---- the tasks ----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Sweep:
  """'sweep_without_exceeding' (touching=False) and 'sweep_without_touching' (touching=True)."""
  touching: bool = False
  family: str = 'constraints'
  primitive: str = 'push'
  order_free: bool = False   # a push can knock a block still to do; the oracle orders them to avoid it

  @property
  def name(self) -> str:
    return 'sweep_without_touching' if self.touching else 'sweep_without_exceeding'

  @property
  def layout(self) -> Layout:
    return TOUCHING if self.touching else EXCEEDING

  @property
  def max_oracle_steps(self) -> int:
    return config.MAX_ORACLE_STEPS[self.name]

  @property
  def template(self) -> str:
    rule = 'touching' if self.touching else 'exceeding'
    return f'sweep {{word:det}} {{swept_obj}} into {{bounds}} without {rule} {{constraint}} .'

  # ---- sampling -------------------------------------------------------------------------------
  def sample(self, key, level: str, cfg) -> base.EpisodeSpec:
    return self.sample_with_textures(key, jnp.asarray(allowed_textures(level)), cfg)

  def sample_with_textures(self, key, allowed, cfg) -> base.EpisodeSpec:
    """sample() with the level's bool [3, T] textures (rectangle, line, block) as an array."""
    chex.assert_shape(allowed, (3, assets.NUM_TEXTURES))
    lay = self.layout
    ks = jax.random.split(key, 10)
    n = jax.random.choice(ks[0], 3, p=jnp.asarray(_NUM_P)) + 1
    det_value = jnp.where(_DET_VALUE == 0, n, _DET_VALUE)
    det = jax.random.categorical(ks[1], jnp.where(det_value <= n, 0.0, -jnp.inf))
    count = det_value[det]
    det_word = jnp.asarray(prompts.word_ids(DET_WORDS))[det]
    side = jnp.where(jax.random.bernoulli(ks[2]), 1.0, -1.0)   # sign of y of the target region

    rect_t, ok1 = common.sample_texture(ks[3], allowed[0])
    line_t, ok2 = common.sample_texture(ks[4], allowed[1], jnp.arange(assets.NUM_TEXTURES) == rect_t)
    used = (jnp.arange(assets.NUM_TEXTURES) == rect_t) | (jnp.arange(assets.NUM_TEXTURES) == line_t)
    tgt_t, ok3 = common.sample_texture(ks[5], allowed[2], used)
    dis_t, ok4 = common.sample_texture(ks[6], allowed[2], used | (jnp.arange(assets.NUM_TEXTURES) == tgt_t))

    slot = jnp.arange(KP)
    group_i = jnp.where(TARGET_SLOTS, slot, slot - MAX_TARGETS)
    active = group_i < n
    is_target = jnp.asarray(TARGET_SLOTS) & active
    # The two regions are further apart than any spacing, so each group is placed on its own.
    xy_t, f_t, u_t = _place_group(jax.random.fold_in(ks[7], 0), _region(side), active[:MAX_TARGETS],
                                  cfg.placement_tries)
    xy_d, f_d, u_d = _place_group(jax.random.fold_in(ks[7], 1), _region(-side), active[MAX_TARGETS:],
                                  cfg.placement_tries)
    xy = jnp.concatenate([xy_t, xy_d], 0)
    failed, tries = f_t | f_d, u_t + u_d
    yaw = common.random_yaw(ks[8], (KP,))
    pick_pose = jnp.where(active[:, None], jnp.concatenate([xy, yaw[:, None]], -1), 0.0)

    rx, ry = lay.rect_xy
    line_x = rx + jax.random.uniform(ks[9], minval=lay.line_dx[0], maxval=lay.line_dx[1])
    fix_pose = jnp.stack([jnp.array([rx, ry, 0.0]), jnp.stack([line_x, jnp.float32(ry), jnp.float32(0.0)])])
    init_pose = jnp.concatenate([pick_pose, fix_pose], 0).astype(jnp.float32)

    shape = jnp.concatenate([jnp.where(active, assets.SHAPE_INDEX['small_block'], 0),
                             jnp.array([assets.SHAPE_INDEX['three_sided_rectangle'],
                                        assets.SHAPE_INDEX['line']])]).astype(jnp.int32)
    texture = jnp.concatenate([jnp.where(is_target, tgt_t, jnp.where(active, dis_t, 0)),
                               jnp.stack([rect_t, line_t])]).astype(jnp.int32)
    scale = np.ones((K, 3), np.float32)
    scale[RECT_SLOT, :2] = lay.rect_scale
    scale[LINE_SLOT, :2] = (lay.line_width / _LINE['width'], lay.line_length / _LINE['length'])
    fixture_active = jnp.ones((KF,), bool)

    tokens, img_ref, mask = prompts.build(
        self.template, cfg.prompt_len, words={'det': det_word},
        images={'swept_obj': 1, 'bounds': 1 + RECT_SLOT, 'constraint': 1 + LINE_SLOT})
    goal = self._goal(line_x, side, is_target, active & ~jnp.asarray(TARGET_SLOTS), count, n)
    return base.EpisodeSpec(
        shape=shape, texture=texture, scale=jnp.asarray(scale), active=jnp.concatenate([active, fixture_active]),
        init_pose=init_pose, prompt_tokens=tokens, prompt_img_ref=img_ref, prompt_mask=mask,
        scene_pose=pick_pose.astype(jnp.float32), scene_active=jnp.zeros((K,), bool), goal=goal,
        sampling_failed=failed | ~(ok1 & ok2 & ok3 & ok4), sampling_tries=tries)

  def _goal(self, line_x, side, is_target, is_distractor, count, n):
    lay = self.layout
    rx, ry = lay.rect_xy
    depth = _RECT['depth'] * lay.rect_scale[0]
    width = _RECT['width'] * lay.rect_scale[1]
    back, front = rx - 0.5 * depth, rx + 0.5 * depth
    inner = 0.5 * width - WALL
    line_hx = 0.5 * lay.line_width
    line = _box(line_x - line_hx, line_x + line_hx, ry - 0.5 * lay.line_length, ry + 0.5 * lay.line_length)
    if self.touching:
      zone = _box(jnp.float32(back + WALL), jnp.float32(front), jnp.float32(ry - inner), jnp.float32(ry + inner))
      exceed = jnp.asarray(_NO_BOX)
      row_x = jnp.float32(rx)
    else:
      zone = _box(line_x + line_hx, jnp.float32(front), jnp.float32(ry - inner), jnp.float32(ry + inner))
      exceed = _box(jnp.float32(back), line_x + line_hx, jnp.float32(ry - 0.5 * width),
                    jnp.float32(ry + 0.5 * width))
      # The row keeps ROW_FRONT_MARGIN from the open side rather than sitting mid-zone: a placed block
      # that a later push disturbs, or a pushed block sliding on at release (1-2 cm), moves toward the
      # line (every push runs -x), where any overlap fails the episode, while a block left sticking out
      # of the open side is only pushed in again.
      row_x = jnp.maximum(0.5 * (line_x + line_hx + front), front - HALF_DIAG - ROW_FRONT_MARGIN)
    # Far side first: a later push then never sweeps over an earlier placed block.
    dy = lay.slot_dy * jnp.array([-1.0, 0.0, 1.0]) * side
    slots = jnp.stack([jnp.full((3,), row_x), ry + dy], -1).astype(jnp.float32)
    return dict(target=is_target, distractor=is_distractor, count=count.astype(jnp.int32),
                num_targets=n.astype(jnp.int32), zone=zone, line=line, exceed=exceed, slots=slots,
                side=side.astype(jnp.float32), line_pts=_box_points(line).astype(jnp.float32))

  def init_progress(self, spec) -> jax.Array:
    return jnp.zeros((base.PROGRESS_SIZE,), jnp.int32)

  # ---- checks ---------------------------------------------------------------------------------
  def monitor(self, spec, pos, quat) -> jax.Array:
    chex.assert_shape(pos, (KP, 3))
    g = spec.goal
    active = spec.active[:KP]
    xy, yaw = pos[:, :2], base.quat_yaw(quat)
    touched = footprint_overlaps(g['line'], xy, yaw) & active
    crossed = footprint_overlaps(g['exceed'], xy, yaw) & active
    entered = footprint_overlaps(g['zone'], xy, yaw) & g['distractor']
    return jnp.stack([common.out_of_workspace_flag(pos, active), touched.any(), crossed.any(), entered.any()])

  def milestones(self, spec, progress):
    # the target blocks in the zone after the last push, up to the count asked for
    return jnp.minimum(progress[1], spec.goal['count']).astype(jnp.int32), spec.goal['count'].astype(jnp.int32)

  def zone_count(self, spec, obj) -> jax.Array:
    return jnp.sum(footprint_inside(spec.goal['zone'], obj.pos[:, :2], obj.yaw) & spec.goal['target'])

  def check(self, spec, obj, progress, flags):
    now = self.monitor(spec, obj.pos, obj.quat)
    f = flags | now
    fi = base.FAILURE_INDEX
    constraint = f[1] if self.touching else f[2]
    constraint_code = fi['constraint_touched'] if self.touching else fi['constraint_crossed']
    count = self.zone_count(spec, obj)
    failure = jnp.where(f[0], fi['out_of_workspace'],
              jnp.where(constraint, constraint_code,
              jnp.where(f[3], fi['distractor_in_goal'],
              jnp.where(count > spec.goal['count'], fi['too_many_in_zone'], 0)))).astype(jnp.int32)
    success = (count == spec.goal['count']) & (failure == 0)
    progress = progress.at[0].add(1).at[1].set(count.astype(jnp.int32))
    return success, failure, progress

  # ---- oracle ---------------------------------------------------------------------------------
  def _hop(self, spec, xy, slot):
    """(waypoint, phase) of a block's next push toward a slot."""
    if not self.touching:
      return slot, jnp.int32(INTO)
    lay, g = self.layout, spec.goal
    zone = g['zone']
    lane_side = jnp.where(jnp.abs(xy[1]) > 0.01, jnp.sign(xy[1]), g['side'])
    lane_y = zone[1] + lane_side * lay.lane_y
    front = zone[0] + zone[3]
    inside = (xy[0] < front + HALF_DIAG) & (jnp.abs(xy[1] - zone[1]) < zone[4] + WALL + HALF_DIAG)
    beside = (jnp.abs(xy[0] - slot[0]) < 0.03) & (jnp.abs(xy[1] - zone[1]) >= zone[4] + WALL + HALF_DIAG)
    shadow = jnp.abs(xy[1] - g['line'][1]) < lay.shadow
    line_far = g['line'][0] + g['line'][3]
    out_wp = jnp.stack([jnp.maximum(xy[0], line_far + 0.06), lane_y])
    lane_wp = jnp.stack([slot[0], lane_y])
    into = inside | beside
    wp = jnp.where(into, slot, jnp.where(shadow, out_wp, lane_wp))
    phase = jnp.where(into, INTO, jnp.where(shadow, OUT_OF_SHADOW, TO_LANE))
    return wp, phase.astype(jnp.int32)

  def _candidates(self, spec, obj):
    """Every (block, slot) hop, vmapped: dict of [KP * 3] arrays (block, wp, phase, ok, clean, clear,
    pref, score); clear is the hop's clearance (clean: >= CLEAR_MARGIN), pref the slot order / phase /
    length part of score."""
    g = spec.goal
    active = spec.active[:KP]
    xy = obj.pos[:, :2]
    pending = g['target'] & ~footprint_inside(g['zone'], xy, obj.yaw)
    near = (jnp.linalg.norm(g['slots'][:, None] - xy[None], axis=-1) < FREE_RADIUS) & active[None]   # [3, KP]
    line_on = jnp.ones(g['line_pts'].shape[0], bool)

    def one(i, j):
      # exceeding: a block that stopped at a slot but not wholly inside the zone (physics drift) may be
      # pushed on into that same slot, rather than across the row to another one over placed blocks.
      taken = jnp.any(near[j] & ((jnp.arange(KP) != i) | self.touching))
      wp, phase = self._hop(spec, xy[i], g['slots'][j])
      clear = push_clearance(xy[i], wp, xy, active & (jnp.arange(KP) != i)) - HALF_DIAG
      clean = clear >= CLEAR_MARGIN
      if self.touching:
        line_clear = push_clearance(xy[i], wp, g['line_pts'], line_on, plate=False) - HALF_DIAG
        clean = clean & (line_clear >= LINE_MARGIN)
        clear = jnp.minimum(clear, line_clear)
      pref = 100.0 * jnp.asarray(_PHASE_RANK)[phase] - 10.0 * j - jnp.linalg.norm(wp - xy[i])
      score = jnp.where(clean, 0.0, -1e3 + 1e3 * jnp.clip(clear, -0.5, 0.5)) + pref
      return dict(block=i, wp=wp, phase=phase, ok=pending[i] & ~taken, clean=clean, clear=clear,
                  pref=pref, score=score)

    ii, jj = jnp.meshgrid(jnp.arange(KP), jnp.arange(3), indexing='ij')
    return jax.vmap(one)(ii.reshape(-1), jj.reshape(-1))

  def _plan_values(self, spec, obj, depth: int):
    """Exceeding: (candidates, value [KP * 3]): for each hop, the worst clearance (capped at
    CLEAR_MARGIN) of the best plan of up to `depth` hops that starts with it, the later hops predicted
    with kinematic_push; a plan ends when the goal count is met (-inf: no hop left before that)."""
    cand = self._candidates(spec, obj)
    value = jnp.minimum(cand['clear'], CLEAR_MARGIN)
    if depth > 1:
      active = spec.active[:KP]

      def after(block, wp):
        nxt, _, _ = kinematic_push(obj, push_action(obj.pos[block, :2], wp), active, 1)
        c2, v2 = self._plan_values(spec, nxt, depth - 1)
        best = jnp.max(jnp.where(c2['ok'], v2, -jnp.inf))
        return jnp.where(self.zone_count(spec, nxt) >= spec.goal['count'], jnp.inf, best)

      value = jnp.minimum(value, jax.vmap(after)(cand['block'], cand['wp']))
    return cand, value

  def _plan(self, spec, obj):
    """(block index, waypoint xy, phase) of the oracle's next push.

    touching: one step of look-ahead: a clean hop after which a clean hop exists (or the goal count
    is met) beats a clean dead end, which beats the least bad unclean hop.
    exceeding: the hop that starts the plan whose worst hop (to the end, one hop per target) keeps the
    most clearance, capped at CLEAR_MARGIN (ties: the slot order and shortest push of `pref`). The
    slots are 0.055 apart and the plate is 0.08 wide, so once a slot is filled out of the far-side-first
    order, a later diagonal push into the row sweeps over a placed block and carries it over the line
    (the physics' constraint_crossed failures); a one-step look-ahead took a clean dead end there in
    preference to a hop only 1 mm short of CLEAR_MARGIN, forcing a far worse hop later.
    """
    if not self.touching:
      cand, worst = self._plan_values(spec, obj, MAX_TARGETS)
      # 1e5 per metre: 0.2 mm of clearance outweighs the slot order and push length of `pref`; a plan
      # that cannot finish (-inf) ranks below every finite one but stays finite, so argmax keeps to
      # the `ok` hops.
      score = 1e5 * jnp.maximum(worst, -1.0) + cand['pref']
      best = jnp.argmax(jnp.where(cand['ok'], score, -jnp.inf))
      return cand['block'][best].astype(jnp.int32), cand['wp'][best], cand['phase'][best]

    cand = self._candidates(spec, obj)
    active = spec.active[:KP]

    def next_clean(block, wp):
      nxt, _, _ = kinematic_push(obj, push_action(obj.pos[block, :2], wp), active, 1)
      c2 = self._candidates(spec, nxt)
      return (self.zone_count(spec, nxt) >= spec.goal['count']) | jnp.any(c2['ok'] & c2['clean'])

    ahead = jax.vmap(next_clean)(cand['block'], cand['wp'])
    score = cand['score'] + jnp.where(cand['clean'], 2e4, 0.0) + jnp.where(ahead & cand['clean'], 1e4, 0.0)
    best = jnp.argmax(jnp.where(cand['ok'], score, -jnp.inf))
    return cand['block'][best].astype(jnp.int32), cand['wp'][best], cand['phase'][best]

  def oracle(self, spec, obj, progress) -> jax.Array:
    i, wp, _ = self._plan(spec, obj)
    return push_action(obj.pos[i, :2], wp)

  def subprompt(self, spec, obj, progress, length: int):
    i, _, phase = self._plan(spec, obj)
    lane_side = jnp.where(jnp.abs(obj.pos[i, 1]) > 0.01, jnp.sign(obj.pos[i, 1]), spec.goal['side'])
    direction = jnp.where(lane_side > 0, prompts.word_id('east'), prompts.word_id('west'))
    images = {'obj': 1 + i, 'bounds': 1 + RECT_SLOT, 'constraint': 1 + LINE_SLOT}
    cases = [prompts.build(t, length, images=images, words={'dir': direction}) for t in SUBPROMPTS]
    return prompts.select(cases, phase)


SWEEP_WITHOUT_EXCEEDING = Sweep(touching=False)
SWEEP_WITHOUT_TOUCHING = Sweep(touching=True)
TASKS = {t.name: t for t in (SWEEP_WITHOUT_EXCEEDING, SWEEP_WITHOUT_TOUCHING)}


# ---- kinematic episodes (tests; the lead compares these with the physics) ---------------------------
def initial_obj_state(spec) -> base.ObjState:
  p = spec.init_pose[:KP]
  pos = jnp.concatenate([p[:, :2], jnp.zeros_like(p[:, :1])], -1)
  return base.ObjState(pos=pos, yaw=p[:, 2], quat=base.yaw_quat(p[:, 2]))


def kinematic_episode(task: Sweep, spec, num_steps: int | None = None, substeps: int = 16):
  """One oracle episode with kinematic_push, the monitor run along each push's path.

  Returns dict(success, failure, steps, obj, progress, actions [num_steps, 6] (NaN after the end)).
  """
  num_steps = num_steps or config.STEP_LIMIT[task.name]
  active = spec.active[:KP]

  def body(carry, _):
    obj, progress, done, success, failure, steps = carry
    action = task.oracle(spec, obj, progress)
    new_obj, path, yaw_path = kinematic_push(obj, action, active, substeps)
    flags = jax.vmap(lambda p, y: task.monitor(spec, p, base.yaw_quat(y)))(path, yaw_path).any(0)
    s, f, new_progress = task.check(spec, new_obj, progress, flags)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
    steps2 = steps + jnp.where(done, 0, 1)
    return ((keep(new_obj, obj), keep(new_progress, progress), done | s | (f > 0), success | (~done & s),
             jnp.where(done, failure, f), steps2), jnp.where(done, jnp.nan, action))

  carry0 = (initial_obj_state(spec), task.init_progress(spec), jnp.bool_(False), jnp.bool_(False),
            jnp.int32(0), jnp.int32(0))
  (obj, progress, done, success, failure, steps), actions = jax.lax.scan(body, carry0, None, length=num_steps)
  failure = jnp.where(done, failure, base.FAILURE_INDEX['step_limit'])
  return dict(success=success, failure=failure, steps=steps, obj=obj, progress=progress, actions=actions)
