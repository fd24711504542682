"""The reasoning family: same_texture, same_shape, manipulate_old_neighbor, pick_in_order_then_restore.

Slots: Kp = 6 pickables (0..5), Kf = 6 fixtures (slot 6 + j is fixture j); every task moves objects
with suction pick-place. Prompt image placeholders point to bank index 1 + slot.

Semantics follow VIMA-Bench (shared/reference/vima_bench_facts.md), with these deliberate choices:
- same_texture / same_shape: one base at a random pose and yaw, 2 dragged objects and 1 distractor
  placed collision-free outside the base's footprint. Success: both dragged objects within 0.125 m of
  the base centre (0.0875 for a bowl); failure: a distractor within that radius, decided after every
  primitive (not only at the end), so a distractor dropped in and taken out again still fails.
  same_shape groups by assets.SHAPE_PROFILE; the two dragged objects may share a shape (distinct
  shape-texture pairs), because the held-out split has only one square-profile pickable (diamond).
  The oracle packs the two objects at +-0.06 m along the base's local y axis, turned to the base's yaw
  modulo 90 degrees (the collision proxies are boxes), so their boxes keep a 2 cm gap; it picks the
  free one of the two spots, so it also finishes episodes another policy started.
- manipulate_old_neighbor: 3x2 grid (x in {0.375, 0.5, 0.625}, y in {-0.25, 0}), one cell empty, 5
  objects with distinct shape-texture pairs, yaw a random multiple of 90 degrees +-0.1 rad (so that
  neighbours 0.125 m apart never overlap), base at (0.5, 0.25). North = -x, south = +x, west = -y,
  east = +y; the (dragged, direction) pair is drawn uniformly among those whose neighbour cell is
  occupied (every object has one, so no rejection is needed). The neighbour is fixed at reset ("was
  previously at"). Success: both within 0.10 m of the base. Failure 'neighbor_first': the neighbour
  reaches the base while the dragged object has never been there; 'distractor_in_goal': any other
  object within 0.10 m of the base (as VIMA-Bench). VIMA-Bench consumes goals, so an object taken out
  of the base again still counts as in; ours decides success on the current state.
- pick_in_order_then_restore: 6 bases of one shape with distinct textures on a 2x3 grid
  (x in {0.375, 0.625}, y in {-0.25, 0, 0.25}); the object starts on the centre of one of them.
  From benchmark 0.3.0 on, its texture is none of the six bases' (as VIMA-Bench's disjoint texture
  halves); at 0.2.0 it could match a base and vanish on it in the top view.
  Progress is a stage counter: at stage 0 reaching base 2 is 'wrong_order'; at stage 1 reaching the
  original base (restoring before visiting base 2) is 'wrong_order'; the object resting on its
  original base at stage 0 (it starts there) is never counted as a met goal. Success: stage 3, i.e.
  base 1, base 2 and the original base each reached (within 0.05 m) in that order. VIMA-Bench's
  checker leaves the original base out of the "later goals" whenever the object sits on it, so an
  early restore (base 1 -> original -> base 2 -> original) passes there; here it is 'wrong_order'. At L2 the three
  bases the prompt names are in held-out pairings; the other three use train pairings, because each
  base shape has only four held-out textures and the six bases need distinct ones.
- L3-combo (the paper's combinatorial level): the prompt appends "then rotate {obj} by {angle}
  degrees ." for an object the main task leaves in place (the distractor; an uninvolved grid object;
  the restored object). The reference yaw is the object's yaw when the main goal is first met (stored
  in progress); success needs the main goal still met and the object within 15 degrees of reference
  + angle modulo its symmetry. Round pickables are not sampled at L3-combo, and the angle is a
  multiple of 15 degrees whose symmetry-reduced turn is at least 25 degrees (so that not rotating
  always fails). In manipulate_old_neighbor the angle is 90 or 180 degrees and the rotated object's
  shape one those turns change: a grid object turned by 45 degrees in place would hit its
  neighbours' proxy boxes 0.125 m away.
- Any active object leaving the workspace (monitor flag, or its centre after the primitive) is
  'out_of_workspace', which takes precedence over the task's own failures.

`run_episode_kinematic` plays one episode with teleporting pick-place (no physics) so that the real
physics rollouts can be compared with it.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets, config, prompts, version
from envs.tabletop.tasks import base, common

KP = config.FAMILY_SLOTS['reasoning']['pickable']
KF = config.FAMILY_SLOTS['reasoning']['fixture']
K = KP + KF

PACK_OFFSET = 0.06            # m, along the base's local y: two proxy boxes 0.12 apart keep a 2 cm gap
SAME_RADIUS = 0.125           # m, same_texture / same_shape success radius ...
SAME_RADIUS_BOWL = 0.0875     # ... and for a bowl
NEIGHBOR_RADIUS = 0.10
ORDER_RADIUS = 0.05
ROTATE_TOLERANCE = np.deg2rad(15.0)
ROTATE_MIN_TURN = np.deg2rad(25.0)
ROTATE_ANGLES_DEG = np.arange(30, 181, 15)
NEIGHBOR_BASE_XY = (0.5, 0.25)
NEIGHBOR_CELLS_X = (0.375, 0.5, 0.625)
NEIGHBOR_CELLS_Y = (-0.25, 0.0)
ORDER_BASES_X = (0.375, 0.625)
ORDER_BASES_Y = (-0.25, 0.0, 0.25)
DIRECTIONS = ('north', 'south', 'west', 'east')   # -x, +x, -y, +y
DIRECTION_STEP = ((-1, 0), (1, 0), (0, -1), (0, 1))  # (d ix, d iy)

# progress words
P_MAIN, P_STAGE = 0, 1          # task-specific: objects in / stage counter
P_EVER = 2                      # manipulate_old_neighbor: dragged object has reached the base
P_COMBO_STARTED, P_REF_MRAD = 5, 6

_BOWL = assets.SHAPE_INDEX['bowl']
_PAN = assets.SHAPE_INDEX['pan']
_OOW = base.FAILURE_INDEX['out_of_workspace']


def _base_clearance() -> np.ndarray:
  """f32 [NUM_SHAPES] footprint radius of each fixture (pan: with its handle)."""
  r = np.zeros(assets.NUM_SHAPES, np.float32)
  for name, d in assets.FIXTURE_DIMS.items():
    i = assets.SHAPE_INDEX[name]
    if 'radius' in d:
      r[i] = d['radius'] + d.get('handle_length', 0.0)
    elif 'half' in d:
      r[i] = d['half'] * np.sqrt(2.0)
  return r


BASE_CLEARANCE = _base_clearance()


def level_tables(level: str) -> dict[str, np.ndarray]:
  """What a level changes, as arrays, so that one compiled sampler can serve every level.

  pick / base: bool [NUM_SHAPES, NUM_TEXTURES] pairs to draw pickables / bases from; base_rest: pairs
  for bases the prompt does not name; combo: bool [] the L3-combo rotate instruction is appended.
  """
  pick = assets.allowed_pairings(level, 'pickable')
  if level == 'L3-combo':  # the rotated object must show its turn
    pick = pick & (assets.SYMMETRY_ORDER != assets.CONTINUOUS)[:, None]
  rest = assets.allowed_pairings('L1' if level == 'L2' else level, 'base')
  return dict(pick=pick, base=assets.allowed_pairings(level, 'base'), base_rest=rest,
              combo=np.bool_(level == 'L3-combo'))


def stacked_level_tables(levels=assets.LEVELS) -> dict[str, np.ndarray]:
  """level_tables of several levels stacked on a leading axis (index it with a traced level id)."""
  tables = [level_tables(lv) for lv in levels]
  return {k: np.stack([t[k] for t in tables]) for k in tables[0]}


def _as_tables(level):
  tables = level_tables(level) if isinstance(level, str) else level
  return {k: jnp.asarray(v) for k, v in tables.items()}


def _wrap_quarter(a):
  """a modulo 90 degrees, in [-45, 45): the proxy box looks the same after a quarter turn."""
  q = 0.5 * jnp.pi
  return (a + 0.5 * q) % q - 0.5 * q


def _rot2(yaw, v):
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _action(pick_xy, place_xy, turn):
  """Suction at yaw 0 on pick and `turn` on place: the object turns by `turn`."""
  return jnp.array([pick_xy[0], pick_xy[1], 0.0, place_xy[0], place_xy[1], turn], jnp.float32)


def _empty_slots():
  return dict(shape=jnp.zeros((K,), jnp.int32), texture=jnp.zeros((K,), jnp.int32),
              active=jnp.zeros((K,), bool), pose=jnp.zeros((K, 3), jnp.float32))


def _set(slots, k, shape, texture, pose):
  return dict(shape=slots['shape'].at[k].set(shape), texture=slots['texture'].at[k].set(texture),
              active=slots['active'].at[k].set(True), pose=slots['pose'].at[k].set(pose))


class _Draws:
  """Uniforms from one PRNG call, handed out in order while tracing.

  Every jax.random call inlines its own hash into the compiled program; drawing all of a sampler's
  discrete choices at once keeps the family's compile time small.
  """

  def __init__(self, key, n: int = 64):
    self._u, self._n, self._i = jax.random.uniform(key, (n,)), n, 0

  def take(self, m: int):
    if self._i + m > self._n:
      raise ValueError(f'_Draws: {self._i + m} uniforms wanted, {self._n} drawn')
    self._i += m
    return self._u[self._i - m:self._i]

  def one(self):
    return self.take(1)[0]


def _choice(u, mask):
  """Index drawn uniformly among mask's True entries (u uniform in [0, 1)); 0 if none."""
  c = jnp.cumsum(mask.astype(jnp.float32))
  return jnp.minimum(jnp.sum(c <= u * c[-1]), mask.shape[0] - 1).astype(jnp.int32)


def _pairs(draws, allowed, n: int, distinct_shapes: bool):
  """n distinct (shape, texture) pairs from bool [S, T] allowed -> (shape [n], texture [n], ok)."""
  num_t = allowed.shape[1]
  shapes, textures, ok = [], [], jnp.bool_(True)
  for _ in range(n):
    flat = allowed.reshape(-1)
    idx = _choice(draws.one(), flat)
    ok = ok & flat.any()
    sh, tx = idx // num_t, idx % num_t
    shapes.append(sh); textures.append(tx)
    allowed = allowed.at[sh, tx].set(False)
    if distinct_shapes:
      allowed = allowed.at[sh, :].set(False)
  return jnp.stack(shapes).astype(jnp.int32), jnp.stack(textures).astype(jnp.int32), ok


def _placements(key, radius, region, tries: int, placed_xy, placed_r):
  """common.sample_placements' semantics (first valid of `tries` candidates per object, failure
  reported), with every candidate drawn in one PRNG call."""
  n = radius.shape[0]
  u = jax.random.uniform(key, (n, tries, 2))
  cand = jnp.stack([region[0] + u[..., 0] * (region[1] - region[0]),
                    region[2] + u[..., 1] * (region[3] - region[2])], -1)
  xy_all, r_all = placed_xy, placed_r
  out, failed, used = [], jnp.bool_(False), jnp.int32(0)
  for i in range(n):
    d = jnp.linalg.norm(cand[i][:, None, :] - xy_all[None, :, :], axis=-1)
    valid = jnp.all(d >= radius[i] + r_all[None, :], axis=1)
    first = jnp.argmax(valid)
    pick = jnp.where(valid.any(), first, tries - 1)
    out.append(cand[i, pick])
    xy_all = jnp.concatenate([xy_all, cand[i, pick][None]], 0)
    r_all = jnp.concatenate([r_all, radius[i][None]], 0)
    failed = failed | ~valid.any()
    used = used + jnp.where(valid.any(), first + 1, tries)
  return jnp.stack(out), failed, used


def _yaw(u):
  return (2.0 * u - 1.0) * jnp.pi


def _rotation_ok(angles_deg, order):
  """bool [..., A]: turning a shape of symmetry `order` by each angle visibly changes it."""
  angles = jnp.deg2rad(jnp.asarray(angles_deg, jnp.float32))
  return base.yaw_error(angles, 0.0, jnp.asarray(order)[..., None]) >= ROTATE_MIN_TURN


def _sample_rotation(u, shape, angles_deg=ROTATE_ANGLES_DEG):
  """(angle rad f32, angle word id i32) for rotating an object of `shape` at L3-combo."""
  ok = _rotation_ok(angles_deg, jnp.asarray(assets.SYMMETRY_ORDER)[shape])
  i = _choice(u, ok)
  words = jnp.asarray(prompts.word_ids([str(a) for a in angles_deg]))
  return jnp.deg2rad(jnp.asarray(angles_deg, jnp.float32))[i], words[i]


def _pack_spot(spec, obj, k, base_slot, offset=PACK_OFFSET):
  """The free one of the base's two packing spots for object k (the other objects' current poses)."""
  bpose = spec.init_pose[base_slot]
  spots = bpose[None, :2] + _rot2(bpose[2], jnp.array([[0.0, -offset], [0.0, offset]]))
  others = spec.active[:KP] & (jnp.arange(KP) != k)
  d = jnp.linalg.norm(spots[:, None, :] - obj.pos[None, :, :2], axis=-1)
  d = jnp.min(jnp.where(others[None, :], d, jnp.inf), axis=1)
  spot = jnp.argmax(jnp.minimum(d, 2 * offset + 0.03))  # ties (both free) go to the first spot
  turn = _wrap_quarter(bpose[2] - obj.yaw[k])
  return spots[spot], turn


def _put_subprompt(obj_slot, base_slot, length):
  return prompts.build('put {obj} into {base} .', length,
                       images=dict(obj=1 + obj_slot, base=1 + base_slot))


@dataclasses.dataclass(frozen=True)
class _ReasoningTask:
  """Shared machinery: spec assembly, the L3-combo rotation phase, workspace failures."""
  name: str = ''
  family: str = 'reasoning'
  primitive: str = 'pick_place'
  order_free: bool = False

  # --- to be provided by each task ---------------------------------------------------------------
  template: str = ''
  rotate_angles: tuple = tuple(int(a) for a in ROTATE_ANGLES_DEG)  # L3-combo angles (degrees)

  def _sample_scene(self, draws, key, tables, cfg):
    """draws: _Draws; key: for placements.

    -> (slots dict, goal dict, prompt images, prompt words, rot_obj i32, sampling failed, tries).
    """
    raise NotImplementedError

  def _main(self, spec, obj, progress):
    """-> (main goal met bool, task failure i32, progress)."""
    raise NotImplementedError

  def _main_move(self, spec, obj, progress):
    """-> (action f32 [6], moved slot i32, base slot i32) of the main phase's next step."""
    raise NotImplementedError

  def _main_total(self, spec):
    """i32 []: how many sub-goals of the main goal progress[P_MAIN] counts."""
    raise NotImplementedError

  # --- the protocol -------------------------------------------------------------------------------
  def sample(self, key, level, cfg) -> base.EpisodeSpec:
    """level: a name from assets.LEVELS, or its level_tables (possibly traced: one compile, all levels)."""
    tables = _as_tables(level)
    k_draws, k_place = jax.random.split(key)
    draws = _Draws(k_draws)
    u_rot = draws.one()
    slots, goal, images, words, rot_obj, failed, tries = self._sample_scene(draws, k_place, tables, cfg)
    combo = tables['combo']
    angle, angle_word = _sample_rotation(u_rot, slots['shape'][rot_obj], self.rotate_angles)
    plain = prompts.build(self.template, cfg.prompt_len, images=images, words=words)
    rotate = prompts.build(self.template[:-1].rstrip() + ' then rotate {rot_obj} by {word:angle} degrees .',
                           cfg.prompt_len, images=dict(images, rot_obj=1 + rot_obj),
                           words=dict(words, angle=angle_word))
    tokens, img_ref, mask = prompts.select([plain, rotate], combo.astype(jnp.int32))
    goal = dict(goal, combo=combo, rot_obj=jnp.int32(rot_obj),
                rot_angle=jnp.where(combo, angle, 0.0).astype(jnp.float32))
    return base.EpisodeSpec(
        shape=slots['shape'], texture=slots['texture'], scale=jnp.ones((K, 3), jnp.float32),
        active=slots['active'], init_pose=slots['pose'],
        prompt_tokens=tokens, prompt_img_ref=img_ref, prompt_mask=mask,
        scene_pose=slots['pose'][:KP], scene_active=jnp.zeros((K,), bool), goal=goal,
        sampling_failed=jnp.asarray(failed, bool), sampling_tries=jnp.asarray(tries, jnp.int32))

  def init_progress(self, spec):
    return jnp.zeros((base.PROGRESS_SIZE,), jnp.int32)

  def monitor(self, spec, pos, quat):
    oow = common.out_of_workspace_flag(pos, spec.active[:KP])
    return jnp.array([oow, False, False, False])

  def _rotation_target(self, spec, progress):
    return progress[P_REF_MRAD].astype(jnp.float32) / 1000.0 + spec.goal['rot_angle']

  def milestones(self, spec, progress):
    # an L3-combo rotation is one more, met only by success
    total = self._main_total(spec) + spec.goal['combo'].astype(jnp.int32)
    return progress[P_MAIN].astype(jnp.int32), total.astype(jnp.int32)

  def _rotation_phase(self, spec, obj, progress):
    """The next step is the L3-combo rotation: the main goal was met and still is."""
    main_ok, _, _ = self._main(spec, obj, progress)
    return spec.goal['combo'] & (progress[P_COMBO_STARTED] > 0) & main_ok

  def check(self, spec, obj, progress, flags):
    main_ok, fail, progress = self._main(spec, obj, progress)
    r = spec.goal['rot_obj']
    started = progress[P_COMBO_STARTED] > 0
    order = jnp.asarray(assets.SYMMETRY_ORDER)[spec.shape[r]]
    rotated = base.yaw_error(obj.yaw[r], self._rotation_target(spec, progress), order) <= ROTATE_TOLERANCE
    success = main_ok & jnp.where(spec.goal['combo'], started & rotated, True)
    start_now = main_ok & ~started
    ref = jnp.round(obj.yaw[r] * 1000.0).astype(jnp.int32)
    progress = progress.at[P_COMBO_STARTED].set(jnp.where(start_now, 1, progress[P_COMBO_STARTED]))
    progress = progress.at[P_REF_MRAD].set(jnp.where(start_now, ref, progress[P_REF_MRAD]))
    oow = flags[0] | ~jnp.all(common.in_workspace(obj.pos[:, :2]) | ~spec.active[:KP])
    fail = jnp.where(oow, _OOW, fail).astype(jnp.int32)
    return success & (fail == 0), fail, progress

  def _rotate_move(self, spec, obj, progress):
    r = spec.goal['rot_obj']
    xy = obj.pos[r, :2]
    turn = base.wrap_angle(self._rotation_target(spec, progress) - obj.yaw[r])
    return _action(xy, xy, turn)

  def oracle(self, spec, obj, progress):
    action, _, _ = self._main_move(spec, obj, progress)
    return jnp.where(self._rotation_phase(spec, obj, progress), self._rotate_move(spec, obj, progress),
                     action)

  def subprompt(self, spec, obj, progress, length):
    _, moved, base_slot = self._main_move(spec, obj, progress)
    put = _put_subprompt(moved, base_slot, length)
    angle_deg = jnp.round(jnp.rad2deg(spec.goal['rot_angle']) / 15.0).astype(jnp.int32) * 15
    word = jnp.asarray(prompts.word_ids([str(a) for a in range(0, 181, 15)]))[
        jnp.clip(angle_deg // 15, 0, 12)]
    rot = prompts.build('rotate {obj} by {word:angle} degrees .', length,
                        images=dict(obj=1 + spec.goal['rot_obj']), words=dict(angle=word))
    return prompts.select([put, rot], self._rotation_phase(spec, obj, progress).astype(jnp.int32))


# ---------------------------------------------------------------------------------------------------
# same_texture / same_shape


@dataclasses.dataclass(frozen=True)
class _GroupIntoBase(_ReasoningTask):
  """Two dragged objects that share a property with the base, one distractor that does not."""
  by: str = 'texture'  # 'texture' or 'profile'

  def _sample_kinds(self, draws, tables):
    """-> base shape, base texture, dragged (shape [2], texture [2]), distractor (shape, texture), ok."""
    pick = tables['pick']
    bases = tables['base']
    if self.by == 'texture':
      tex_ok = bases.any(0) & (pick.sum(0) >= 2)
      t = _choice(draws.one(), tex_ok)
      b = _choice(draws.one(), bases[:, t])
      same = jnp.arange(assets.NUM_TEXTURES) == t
      ds, dt, ok1 = _pairs(draws, pick & same[None, :], 2, distinct_shapes=True)
      xs, xt, ok2 = _pairs(draws, pick & ~same[None, :], 1, distinct_shapes=True)
      ok = tex_ok.any() & ok1 & ok2
    else:
      flat = bases.reshape(-1)
      i = _choice(draws.one(), flat)
      b, t = (i // assets.NUM_TEXTURES).astype(jnp.int32), (i % assets.NUM_TEXTURES).astype(jnp.int32)
      profile = jnp.asarray(assets.SHAPE_PROFILE)
      same = profile == profile[b]
      ds, dt, ok1 = _pairs(draws, pick & same[:, None], 2, distinct_shapes=False)
      xs, xt, ok2 = _pairs(draws, pick & ~same[:, None], 1, distinct_shapes=True)
      ok = ok1 & ok2
    return b, t, (ds, dt), (xs[0], xt[0]), ok

  def _sample_scene(self, draws, key, tables, cfg):
    b, t, (ds, dt), (xs, xt), ok = self._sample_kinds(draws, tables)
    # keep starts clear of the base and of the packing spots' proxy boxes at any yaw
    clear = jnp.maximum(jnp.asarray(BASE_CLEARANCE)[b], PACK_OFFSET + common.PICKABLE_RADIUS)
    margin = assets.FIXTURE_DIMS['container']['half']
    region = common.workspace_region(margin)
    base_xy = region[jnp.array([0, 2])] + draws.take(2) * (
        region[jnp.array([1, 3])] - region[jnp.array([0, 2])])
    yaws = _yaw(draws.take(4))
    xy, failed, tries = _placements(
        key, jnp.full((3,), common.PICKABLE_RADIUS), common.workspace_region(), cfg.placement_tries,
        placed_xy=base_xy[None], placed_r=clear[None])
    slots = _empty_slots()
    shapes = (ds[0], ds[1], xs)
    textures = (dt[0], dt[1], xt)
    for k in range(3):
      slots = _set(slots, k, shapes[k], textures[k], jnp.concatenate([xy[k], yaws[k:k + 1]]))
    slots = _set(slots, KP, b, t, jnp.concatenate([base_xy, yaws[3:4]]))
    radius = jnp.where(b == _BOWL, SAME_RADIUS_BOWL, SAME_RADIUS).astype(jnp.float32)
    goal = dict(base=jnp.int32(KP), radius=radius,
                dragged=jnp.arange(KP) < 2, distractor=jnp.arange(KP) == 2,
                tie_order=jnp.arange(KP, dtype=jnp.int32))   # the oracle's order (base.Task.order_free)
    return slots, goal, dict(base_obj=1 + KP), {}, jnp.int32(2), failed | ~ok, tries

  def _in_base(self, spec, obj):
    g = spec.goal
    return common.xy_dist(obj.pos, spec.init_pose[g['base']]) <= g['radius']

  def _main_total(self, spec):
    return jnp.sum(spec.goal['dragged']).astype(jnp.int32)

  def _main(self, spec, obj, progress):
    g = spec.goal
    inside = self._in_base(spec, obj) & spec.active[:KP]
    done = jnp.all(inside | ~g['dragged'])
    fail = jnp.where(jnp.any(inside & g['distractor']), base.FAILURE_INDEX['distractor_in_goal'], 0)
    progress = progress.at[P_MAIN].set(jnp.sum(inside & g['dragged']).astype(jnp.int32))
    return done, fail, progress

  def _main_move(self, spec, obj, progress):
    g = spec.goal
    todo = g['dragged'] & ~self._in_base(spec, obj)
    k = base.first_in_order(todo, g['tie_order'])  # all done: re-place object 0 where it is (never executed)
    spot, turn = _pack_spot(spec, obj, k, g['base'])
    action = _action(obj.pos[k, :2], spot, turn)
    idle = _action(obj.pos[0, :2], obj.pos[0, :2], 0.0)
    return jnp.where(todo.any(), action, idle), k, g['base']


# ---------------------------------------------------------------------------------------------------
# manipulate_old_neighbor


@dataclasses.dataclass(frozen=True)
class _ManipulateOldNeighbor(_ReasoningTask):
  # a grid object turned in place must stay square to the grid, or its proxy box hits a neighbour
  rotate_angles: tuple = (90, 180)

  def _sample_scene(self, draws, key, tables, cfg):
    nx, ny = len(NEIGHBOR_CELLS_X), len(NEIGHBOR_CELLS_Y)
    n_cells, n_obj = nx * ny, nx * ny - 1
    empty = jnp.minimum(jnp.floor(draws.one() * n_cells), n_cells - 1).astype(jnp.int32)
    # occupied cells in a random order: object k sits in cell cells[k]
    order = jnp.argsort(draws.take(n_cells - 1))
    occupied = jnp.where(jnp.arange(n_cells - 1) >= empty, jnp.arange(n_cells - 1) + 1,
                         jnp.arange(n_cells - 1))
    cells = occupied[order]
    slot_at = jnp.full((n_cells,), -1, jnp.int32).at[cells].set(jnp.arange(n_obj, dtype=jnp.int32))
    ix, iy = cells // ny, cells % ny
    step = jnp.asarray(DIRECTION_STEP)
    jx, jy = ix[:, None] + step[None, :, 0], iy[:, None] + step[None, :, 1]
    inside = (jx >= 0) & (jx < nx) & (jy >= 0) & (jy < ny)
    neighbor = jnp.where(inside, slot_at[jnp.clip(jx, 0, nx - 1) * ny + jnp.clip(jy, 0, ny - 1)], -1)
    valid = neighbor >= 0                                               # [n_obj, 4]
    pair = _choice(draws.one(), valid.reshape(-1))
    dragged, direction = (pair // 4).astype(jnp.int32), (pair % 4).astype(jnp.int32)
    other = neighbor[dragged, direction].astype(jnp.int32)

    # the rotated object (L3-combo) is one the main task leaves alone, of a shape that a
    # quarter or half turn visibly changes
    spare = (jnp.arange(n_obj) != dragged) & (jnp.arange(n_obj) != other)
    rot_obj = _choice(draws.one(), spare)
    pick = tables['pick']
    turnable = _rotation_ok(self.rotate_angles, assets.SYMMETRY_ORDER).any(-1)
    rot_pick = pick & jnp.where(tables['combo'], turnable, True)[:, None]
    s4, t4, ok1 = _pairs(draws, pick, n_obj - 1, distinct_shapes=False)
    used = jnp.zeros_like(pick).at[s4, t4].set(True)
    sr, tr, ok2 = _pairs(draws, rot_pick & ~used, 1, distinct_shapes=False)
    ok1 = ok1 & ok2
    # the other objects fill the slots other than rot_obj, in order
    rank = jnp.cumsum(jnp.arange(n_obj) != rot_obj) - 1
    is_rot = jnp.arange(n_obj) == rot_obj
    s = jnp.where(is_rot, sr[0], s4[jnp.clip(rank, 0, n_obj - 2)])
    t = jnp.where(is_rot, tr[0], t4[jnp.clip(rank, 0, n_obj - 2)])
    bases = tables['base'].reshape(-1)
    bi = _choice(draws.one(), bases)
    bs, bt = (bi // assets.NUM_TEXTURES).astype(jnp.int32), (bi % assets.NUM_TEXTURES).astype(jnp.int32)
    # near-square yaws keep 0.125 m neighbours apart (proxy box half diagonal is 0.07 m)
    quarter = jnp.minimum(jnp.floor(draws.take(n_obj) * 4), 3)
    yaw = quarter * (0.5 * jnp.pi) + 0.1 * (2.0 * draws.take(n_obj) - 1.0)
    x = jnp.asarray(NEIGHBOR_CELLS_X, jnp.float32)[ix]
    y = jnp.asarray(NEIGHBOR_CELLS_Y, jnp.float32)[iy]
    slots = _empty_slots()
    for k in range(n_obj):
      slots = _set(slots, k, s[k], t[k], jnp.stack([x[k], y[k], base.wrap_angle(yaw[k])]))
    byaw = _yaw(draws.one())
    slots = _set(slots, KP, bs, bt, jnp.array([NEIGHBOR_BASE_XY[0], NEIGHBOR_BASE_XY[1], 0.0]).at[2].set(byaw))
    dir_words = jnp.asarray(prompts.word_ids(DIRECTIONS))
    goal = dict(base=jnp.int32(KP), radius=jnp.float32(NEIGHBOR_RADIUS), dragged_obj=dragged,
                neighbor_obj=other, direction=direction)
    images = dict(dragged_obj=1 + dragged, base_obj=1 + KP)
    return slots, goal, images, dict(direction=dir_words[direction]), rot_obj, ~ok1, jnp.int32(0)

  def _in_base(self, spec, obj, k):
    return common.xy_dist(obj.pos[k], spec.init_pose[spec.goal['base']]) <= spec.goal['radius']

  def _main_total(self, spec):
    return jnp.int32(2)   # the dragged object, then its neighbour

  def _main(self, spec, obj, progress):
    g = spec.goal
    d_in = self._in_base(spec, obj, g['dragged_obj'])
    n_in = self._in_base(spec, obj, g['neighbor_obj'])
    ever = (progress[P_EVER] > 0) | d_in
    slots = jnp.arange(KP)
    others = spec.active[:KP] & (slots != g['dragged_obj']) & (slots != g['neighbor_obj'])
    o_in = jnp.any(others & (common.xy_dist(obj.pos, spec.init_pose[g['base']]) <= g['radius']))
    fail = jnp.where(n_in & ~ever, base.FAILURE_INDEX['neighbor_first'],
                     jnp.where(o_in, base.FAILURE_INDEX['distractor_in_goal'], 0))
    progress = progress.at[P_EVER].set(ever.astype(jnp.int32))
    progress = progress.at[P_MAIN].set(d_in.astype(jnp.int32) + n_in.astype(jnp.int32))
    return d_in & n_in, fail, progress

  def _main_move(self, spec, obj, progress):
    g = spec.goal
    d_in = self._in_base(spec, obj, g['dragged_obj'])
    k = jnp.where(d_in, g['neighbor_obj'], g['dragged_obj'])
    spot, turn = _pack_spot(spec, obj, k, g['base'])
    return _action(obj.pos[k, :2], spot, turn), k, g['base']


# ---------------------------------------------------------------------------------------------------
# pick_in_order_then_restore


@dataclasses.dataclass(frozen=True)
class _PickInOrderThenRestore(_ReasoningTask):

  def _sample_base_textures(self, draws, tables, b):
    """Six distinct textures for base shape b: [0..2] are the prompt's bases (see module doc)."""
    named_ok, rest_ok = tables['base'][b], tables['base_rest'][b]
    used = jnp.zeros((assets.NUM_TEXTURES,), bool)
    out, ok = [], jnp.bool_(True)
    for i in range(6):
      row = named_ok if i < 3 else rest_ok
      free = row & ~used
      t, any_ok = _choice(draws.one(), free), free.any()
      out.append(t); used = used.at[t].set(True); ok = ok & any_ok
    return jnp.stack(out), ok

  def _sample_scene(self, draws, key, tables, cfg):
    bases = tables['base']
    enough = bases.sum(1) >= 3
    b = _choice(draws.one(), enough)
    tex, ok_t = self._sample_base_textures(draws, tables, b)
    # base i (texture tex[i]) sits in grid cell cells[i]; 0 = original, 1 = first goal, 2 = second
    cells = jnp.argsort(draws.take(6))
    ix, iy = cells // 3, cells % 3
    bx = jnp.asarray(ORDER_BASES_X, jnp.float32)[ix]
    by = jnp.asarray(ORDER_BASES_Y, jnp.float32)[iy]
    byaw = jnp.where(ix == 0, jnp.pi, 0.0)  # a pan's handle points away from the other row
    pick = tables['pick']
    if version.since(cfg.version, '0.3.0'):
      # On a base of its own texture the object vanishes from the top view (VIMA-Bench draws object
      # and base textures from disjoint halves of its list, so it never shows this scene).
      pick = pick & ~jnp.zeros((assets.NUM_TEXTURES,), bool).at[tex].set(True)[None, :]
    s, t, ok_o = _pairs(draws, pick, 1, distinct_shapes=False)
    slots = _empty_slots()
    for i in range(6):
      slots = _set(slots, KP + i, b, tex[i], jnp.stack([bx[i], by[i], byaw[i]]))
    slots = _set(slots, 0, s[0], t[0], jnp.stack([bx[0], by[0], _yaw(draws.one())]))
    seq = jnp.array([KP + 1, KP + 2, KP], jnp.int32)
    goal = dict(sequence=seq, radius=jnp.float32(ORDER_RADIUS))
    images = dict(dragged_obj=1, base_obj_1=1 + KP + 1, base_obj_2=1 + KP + 2)
    return slots, goal, images, {}, jnp.int32(0), ~(ok_t & ok_o & enough.any()), jnp.int32(0)

  def _main_total(self, spec):
    return jnp.int32(3)   # the stages of the order

  def _main(self, spec, obj, progress):
    seq = spec.goal['sequence']
    near = common.xy_dist(obj.pos[0][None], spec.init_pose[seq]) <= spec.goal['radius']  # [3]
    stage = progress[P_STAGE]
    advance = near[jnp.clip(stage, 0, 2)] & (stage < 3)
    # a goal later than the next one; the original base (index 2) only counts from stage 1 on
    later = jnp.where(stage == 0, near[1], jnp.where(stage == 1, near[2], False))
    fail = jnp.where(later & ~advance, base.FAILURE_INDEX['wrong_order'], 0)
    stage = stage + advance.astype(jnp.int32)
    progress = progress.at[P_STAGE].set(stage).at[P_MAIN].set(stage)
    return stage >= 3, fail, progress

  def _main_move(self, spec, obj, progress):
    seq = spec.goal['sequence']
    target = seq[jnp.clip(progress[P_STAGE], 0, 2)]
    return _action(obj.pos[0, :2], spec.init_pose[target, :2], 0.0), jnp.int32(0), target


# ---------------------------------------------------------------------------------------------------

SAME_TEXTURE = _GroupIntoBase(
    name='same_texture', by='texture', order_free=True,
    template='Put all objects with the same texture as {base_obj} into it .')
SAME_SHAPE = _GroupIntoBase(
    name='same_shape', by='profile', order_free=True,
    template='Put all objects with the same profile as {base_obj} into it .')
MANIPULATE_OLD_NEIGHBOR = _ManipulateOldNeighbor(
    name='manipulate_old_neighbor',
    template=('First put {dragged_obj} into {base_obj} then put the object that was previously at its '
              '{word:direction} into the same {base_obj} .'))
PICK_IN_ORDER_THEN_RESTORE = _PickInOrderThenRestore(
    name='pick_in_order_then_restore',
    template=('Put {dragged_obj} into {base_obj_1} then {base_obj_2} . Finally restore it into its '
              'original container .'))

TASKS = {t.name: t for t in (SAME_TEXTURE, SAME_SHAPE, MANIPULATE_OLD_NEIGHBOR,
                             PICK_IN_ORDER_THEN_RESTORE)}


def get(name: str) -> _ReasoningTask:
  return TASKS[name]


def initial_obj_state(spec: base.EpisodeSpec) -> base.ObjState:
  """Pickables resting at their sampled start (what the env's reset puts into physics)."""
  pose = spec.init_pose[:KP]
  pos = jnp.concatenate([pose[:, :2], jnp.zeros_like(pose[:, :1])], -1)
  return base.ObjState(pos=pos, yaw=pose[:, 2], quat=base.yaw_quat(pose[:, 2]))


def run_episode_kinematic(task: _ReasoningTask, key, level, cfg, num_steps: int | None = None):
  """One oracle episode with teleporting pick-place (no physics), unbatched and jittable.

  level: a name or level_tables (as for sample). Stops like the env: on success, on failure, or at
  config.STEP_LIMIT[task]. Returns a dict with
  success, failure (step_limit included), num_steps, actions [T, 6], obj_pos [T + 1, Kp, 3],
  obj_yaw [T + 1, Kp] and the spec.
  """
  limit = config.STEP_LIMIT[task.name] if num_steps is None else num_steps
  spec = task.sample(key, level, cfg)
  obj0 = initial_obj_state(spec)
  active = spec.active[:KP]

  def body(carry, _):
    obj, progress, done, success, failure, steps = carry
    action = task.oracle(spec, obj, progress)
    new = common.kinematic_pick_place(obj, action, active)
    flags = task.monitor(spec, new.pos, new.quat)
    s, f, p = task.check(spec, new, progress, flags)
    keep = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), a, b)
    obj, progress = keep(obj, new), keep(progress, p)
    success = jnp.where(done, success, s)
    failure = jnp.where(done, failure, f)
    steps = steps + (~done).astype(jnp.int32)
    done = done | s | (f > 0)
    return (obj, progress, done, success, failure, steps), (action, obj.pos, obj.yaw)

  init = (obj0, task.init_progress(spec), jnp.bool_(False), jnp.bool_(False), jnp.int32(0),
          jnp.int32(0))
  (obj, progress, done, success, failure, steps), (actions, pos, yaw) = jax.lax.scan(
      body, init, None, length=limit)
  failure = jnp.where(done, failure, base.FAILURE_INDEX['step_limit'])
  return dict(spec=spec, success=success, failure=failure, num_steps=steps, actions=actions,
              obj_pos=jnp.concatenate([obj0.pos[None], pos], 0),
              obj_yaw=jnp.concatenate([obj0.yaw[None], yaw], 0), progress=progress)
