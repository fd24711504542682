"""The rearrange family: 'rearrange' and 'rearrange_then_restore' (Kp = 4 pickables, no fixtures).

Sampling (VIMA-Bench): 1, 2 or 3 dragged objects (p = 0.4 / 0.4 / 0.2) in slots 0..n-1; when one object
is dragged, one distractor in slot 1, which with p = 0.5 sits exactly on the dragged object's target
(the oracle then moves it away first: one more step). All objects have distinct shapes. Targets get a
random yaw; starts keep away from every target. The goal-scene image (bank 0) shows only the dragged
objects at their targets.

Checks (xy only, as VIMA-Bench): phase 1 is met when every dragged object is within 0.10 m of its
target, no distractor is within 0.10 m of a dragged object's target and no dragged object is within
0.10 m of a distractor. 'rearrange' succeeds there. 'rearrange_then_restore' records phase 1 in
progress and then succeeds when every dragged object is back within 0.10 m of its start (and still no
dragged object within 0.10 m of a distractor); a state that meets the restore condition before phase 1
was reached never counts. The only failure is an object leaving the workspace (monitor flag, checked at
every physics step); running out of steps is the env's 'step_limit'.

Departure from VIMA-Bench (its flaw, fixed here): VIMA keeps checking distractors against the phase-1
targets during the restore phase, so a distractor that was moved off a target in phase 1 and put back
where it started (on that target) -- a correct "restore" -- fails the episode. Here the
distractor-on-target rule belongs to phase 1 only; during the restore phase the distractor may stand
anywhere except within 0.10 m of a dragged object. The restore goal covers the dragged objects only
(as VIMA's), so the oracle leaves a moved distractor where it parked it.

Oracle (re-plans from the current state, fixed slot order): take the first dragged object not yet
within 0.05 m of its current goal (target in phase 1, start while restoring); if another object
stands within BLOCK_RADIUS of that goal, move that object first (to its own goal if it is a dragged
object whose goal is clear, else to a free spot); otherwise put the object on its goal, turned to the
goal's yaw (modulo its symmetry). With nothing pending, any object still too close to a goal is moved
to a free spot. Suction yaw convention: yaw0 = 0 and yaw1 = the turn, so the policy never has to read an
absolute yaw that the object's symmetry hides.
"""
from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base, common

KP = config.FAMILY_SLOTS['rearrange']['pickable']
K = KP + config.FAMILY_SLOTS['rearrange']['fixture']
MAX_DRAGGED = 3

SUCCESS_RADIUS = 0.10
# Oracle: an object this close to its goal is done (leaves room for the physics' placement error).
PLACED_RADIUS = 0.05
# Two proxy boxes (half diagonal 0.0707) at any yaw cannot touch beyond this centre distance (plus a
# gap); an object this close to a goal must leave before something is put there.
BLOCK_RADIUS = 2 * common.PICKABLE_RADIUS
# Sampled positions keep this clearance radius from one another: centres at least 2 * SPACING_RADIUS
# apart, 2 cm more than BLOCK_RADIUS, so a physically placed object (about 1 cm off) never blocks
# another goal and the oracle cannot loop.
SPACING_RADIUS = common.PICKABLE_RADIUS + 0.01
FREE_RADIUS = 2 * SPACING_RADIUS

# Sub-prompt kinds, as planned by the oracle.
TO_TARGET, TO_FREE, TO_START = 0, 1, 2
SUBPROMPTS = ('put {obj} as in {scene} .', 'move {obj} away .', 'restore {obj} .')

_NUM_DRAGGED_P = np.array([0.4, 0.4, 0.2])


def _free_grid() -> np.ndarray:
  r = np.asarray(common.workspace_region())
  xs, ys = np.linspace(r[0], r[1], 4), np.linspace(r[2], r[3], 8)
  return np.stack(np.meshgrid(xs, ys, indexing='ij'), -1).reshape(-1, 2).astype(np.float32)


_FREE_GRID = _free_grid()


def place_sequential(u_all, active, region, copy_from=None, radius: float = SPACING_RADIUS):
  """Collision-free xy for n objects in order, each clear of every active one placed before it.

  u_all: uniforms [n, tries, 2] (candidates); active: bool [n] (inactive ones take no tries and are no
  obstacle); copy_from: i32 [n], >= 0 puts object i exactly where object copy_from[i] went (no tries,
  no check). Each object keeps `radius` clearance and takes its first valid candidate. A rolled scan,
  so the compile does not grow with n. Returns (xy [n, 2], failed bool [], tries_used i32 []).
  """
  n, tries = active.shape[0], u_all.shape[1]
  copy_from = jnp.full((n,), -1, jnp.int32) if copy_from is None else copy_from

  def body(carry, i):
    xy_all, on_all, failed, used = carry
    u = u_all[i]
    cand = jnp.stack([region[0] + u[:, 0] * (region[1] - region[0]),
                      region[2] + u[:, 1] * (region[3] - region[2])], -1)
    d = jnp.linalg.norm(cand[:, None, :] - xy_all[None], axis=-1)
    valid = jnp.all((d >= 2 * radius) | ~on_all[None], axis=1)
    first = jnp.argmax(valid)
    ok = valid.any()
    copied = copy_from[i] >= 0
    xy = jnp.where(copied, xy_all[jnp.maximum(copy_from[i], 0)], cand[jnp.where(ok, first, tries - 1)])
    sampled = active[i] & ~copied
    carry = (xy_all.at[i].set(xy), on_all.at[i].set(active[i]), failed | (sampled & ~ok),
             used + jnp.where(sampled, jnp.where(ok, first + 1, tries), 0))
    return carry, None

  init = (jnp.zeros((n, 2), jnp.float32), jnp.zeros((n,), bool), jnp.bool_(False), jnp.int32(0))
  (xy, _, failed, used), _ = jax.lax.scan(body, init, jnp.arange(n))
  return xy, failed, used


class Uniforms:
  """All of a sampler's randomness from ONE flat uniform draw, handed out in static slices.

  Each jax.random call compiles its own threefry kernel (about 0.4 s of CPU each, more for
  multi-dimensional shapes), so one flat draw keeps the samplers cheap to compile.
  """

  def __init__(self, key, size: int):
    self._u = jax.random.uniform(key, (size,), minval=1e-7, maxval=1.0)
    self._next = 0

  def take(self, *shape):
    n = int(np.prod(shape))
    if self._next + n > self._u.shape[0]:
      raise ValueError(f'Uniforms: asked for {self._next + n} numbers, drew {self._u.shape[0]}')
    out = self._u[self._next:self._next + n].reshape(shape)
    self._next += n
    return out

  def gumbel(self, *shape):
    return -jnp.log(-jnp.log(self.take(*shape)))


def categorical(gumbel, mask):
  """Index of a uniform choice among mask's True entries, given Gumbel noise of mask's shape."""
  return jnp.argmax(jnp.where(mask, gumbel, -jnp.inf)).astype(jnp.int32)


def distinct_pairs(gumbel, allowed):
  """n (shape, texture) pairs of distinct shapes from the bool [S, T] `allowed` matrix.

  gumbel: [n, S * T]. Same distribution as common.sample_distinct_pairs (distinct shapes). Returns
  (shape i32 [n], texture i32 [n], ok bool []).
  """
  allowed = jnp.asarray(allowed)
  num_t = allowed.shape[1]
  shapes, textures, ok = [], [], jnp.bool_(True)
  for g in gumbel:
    flat = allowed.reshape(-1)
    idx = categorical(g, flat)
    ok = ok & flat.any()
    sh, tx = idx // num_t, idx % num_t
    shapes.append(sh); textures.append(tx)
    allowed = allowed.at[sh, :].set(False)
  return jnp.stack(shapes), jnp.stack(textures), ok


def min_turn(current_yaw, goal_yaw, symmetry_order):
  """Smallest turn taking current_yaw to goal_yaw modulo the symmetry (0 for round shapes)."""
  order = jnp.maximum(symmetry_order, 1)
  period = 2 * jnp.pi / order
  d = (goal_yaw - current_yaw + 0.5 * period) % period - 0.5 * period
  return jnp.where(symmetry_order == 0, 0.0, d)


@dataclasses.dataclass(frozen=True)
class Rearrange:
  """'rearrange' (restore=False) and 'rearrange_then_restore' (restore=True)."""
  restore: bool = False
  family: str = 'rearrange'
  primitive: str = 'pick_place'

  @property
  def name(self) -> str:
    return 'rearrange_then_restore' if self.restore else 'rearrange'

  # Not order free: a distractor may stand on target 0, and only the oracle's slot order (object 0
  # first, so the distractor goes first) keeps "any later step worded the same" a set of objects that
  # can go now; a restore may find its start taken.
  order_free: bool = False

  @property
  def max_oracle_steps(self) -> int:
    return config.MAX_ORACLE_STEPS[self.name]

  @property
  def template(self) -> str:
    if self.restore:
      return 'Rearrange objects to this setup {scene} and then restore .'
    return 'Rearrange to this {scene} .'

  # ---- sampling -------------------------------------------------------------------------------
  def sample(self, key, level: str, cfg) -> base.EpisodeSpec:
    return self.sample_with_pairings(key, jnp.asarray(assets.allowed_pairings(level)), cfg)

  def sample_with_pairings(self, key, allowed, cfg) -> base.EpisodeSpec:
    """sample() with the level's allowed (shape, texture) matrix given as an array (one compile
    serves every level)."""
    tries = cfg.placement_tries
    num_pairs = allowed.shape[0] * allowed.shape[1]
    r = Uniforms(key, 2 + KP * num_pairs + (2 * MAX_DRAGGED + 2) * tries * 2 + 3 * KP)
    slot = jnp.arange(KP)
    u_n = r.take()
    n = 1 + (u_n >= _NUM_DRAGGED_P[0]).astype(jnp.int32) + (u_n >= _NUM_DRAGGED_P[:2].sum())
    dragged = slot < n
    distractor = (slot == 1) & (n == 1)
    on_target = (n == 1) & (r.take() < 0.5)
    active = dragged | distractor

    shape, texture, pairs_ok = distinct_pairs(r.gumbel(KP, num_pairs), allowed)
    shape = jnp.where(active, shape, 0)
    texture = jnp.where(active, texture, 0)

    # Placement order: targets 0-2, starts 0-2, distractor (copied onto target 0 when it blocks it),
    # the distractor's park spot.
    region = common.workspace_region()
    drag3 = dragged[:MAX_DRAGGED]
    single = (n == 1)[None]
    order_active = jnp.concatenate([drag3, drag3, single, jnp.ones((1,), bool)])
    copy_from = jnp.full((2 * MAX_DRAGGED + 2,), -1, jnp.int32).at[2 * MAX_DRAGGED].set(
        jnp.where(on_target, 0, -1))
    placed, failed, used = place_sequential(r.take(2 * MAX_DRAGGED + 2, tries, 2), order_active, region,
                                            copy_from)
    target, start = placed[:MAX_DRAGGED], placed[MAX_DRAGGED:2 * MAX_DRAGGED]
    dis_xy, park = placed[2 * MAX_DRAGGED], placed[2 * MAX_DRAGGED + 1:]
    yaw = (2 * r.take(3, KP) - 1) * jnp.pi
    start_xy = jnp.concatenate([start, dis_xy[None]], 0)          # slot 3 unused; slot 1 may be the distractor
    start_xy = start_xy.at[1].set(jnp.where(n == 1, dis_xy, start[1]))
    target_xy = jnp.concatenate([target, jnp.zeros((1, 2), jnp.float32)], 0)
    init_pose = jnp.concatenate([start_xy, yaw[0][:, None]], -1)
    init_pose = jnp.where(active[:, None], init_pose, 0.0)
    target_pose = jnp.concatenate([target_xy, yaw[1][:, None]], -1)
    target_pose = jnp.where(dragged[:, None], target_pose, init_pose)

    tokens, img_ref, mask = prompts.build(self.template, cfg.prompt_len,
                                          images={'scene': prompts.SCENE_BANK_INDEX})
    failed = failed | ~pairs_ok
    spec = base.EpisodeSpec(
        shape=shape, texture=texture, scale=jnp.ones((K, 3), jnp.float32), active=active,
        init_pose=init_pose.astype(jnp.float32),
        prompt_tokens=tokens, prompt_img_ref=img_ref, prompt_mask=mask,
        scene_pose=target_pose.astype(jnp.float32), scene_active=dragged,
        goal=dict(target=target_pose.astype(jnp.float32), start=init_pose.astype(jnp.float32),
                  dragged=dragged, distractor=distractor, park=park[0],
                  num_dragged=n.astype(jnp.int32), distractor_on_target=on_target),
        sampling_failed=failed, sampling_tries=used.astype(jnp.int32))
    return spec

  # ---- progress: [0] = phase (0 rearranging, 1 restoring, 2 done) --------------------------------
  def init_progress(self, spec) -> jax.Array:
    return jnp.zeros((base.PROGRESS_SIZE,), jnp.int32)

  def milestones(self, spec, progress):
    # the phases done; plain rearrange has one, which only success marks
    if self.restore:
      return jnp.minimum(progress[0], 2).astype(jnp.int32), jnp.int32(2)
    return jnp.int32(0), jnp.int32(1)

  def _goal_pose(self, spec, progress):
    restoring = progress[0] >= 1
    return jnp.where(restoring, spec.goal['start'], spec.goal['target']), restoring

  # ---- checks -----------------------------------------------------------------------------------
  def monitor(self, spec, pos, quat) -> jax.Array:
    out = common.out_of_workspace_flag(pos, spec.active[:KP])
    return jnp.zeros((base.NUM_MONITOR,), bool).at[0].set(out)

  def conditions(self, spec, obj):
    """(phase-1 met, restore condition met) for the current state, ignoring progress."""
    g = spec.goal
    drag, dis = g['dragged'], g['distractor']
    xy = obj.pos[:, :2]
    at_target = common.xy_dist(xy, g['target'][:, :2]) <= SUCCESS_RADIUS
    at_start = common.xy_dist(xy, g['start'][:, :2]) <= SUCCESS_RADIUS
    # pair [i, j]: distance from dragged i (target or object) to distractor j
    d_tgt = common.xy_dist(g['target'][:, None, :2], xy[None, :, :])
    d_obj = common.xy_dist(xy[:, None, :], xy[None, :, :])
    pair = drag[:, None] & dis[None, :]
    dis_on_target = jnp.any(pair & (d_tgt <= SUCCESS_RADIUS))
    drag_near_dis = jnp.any(pair & (d_obj <= SUCCESS_RADIUS))
    phase1 = jnp.all(at_target | ~drag) & ~dis_on_target & ~drag_near_dis
    restored = jnp.all(at_start | ~drag) & ~drag_near_dis
    return phase1, restored

  def check(self, spec, obj, progress, flags):
    chex.assert_shape(flags, (base.NUM_MONITOR,))
    phase1, restored = self.conditions(spec, obj)
    phase = progress[0]
    if self.restore:
      success = (phase == 1) & restored
      new_phase = jnp.where(success, 2, jnp.where((phase == 0) & phase1, 1, phase))
    else:
      success = (phase == 0) & phase1
      new_phase = jnp.where(success, 2, phase)
    failure = jnp.where(flags[0], base.FAILURE_INDEX['out_of_workspace'], 0).astype(jnp.int32)
    success = success & (failure == 0)
    return success, failure, progress.at[0].set(new_phase.astype(jnp.int32))

  # ---- oracle -----------------------------------------------------------------------------------
  def plan(self, spec, obj, progress):
    """The oracle's next move: (mover slot, dest xy [2], turn, sub-prompt kind)."""
    g = spec.goal
    goal_pose, restoring = self._goal_pose(spec, progress)
    active = spec.active[:KP]
    drag = g['dragged']
    xy = obj.pos[:, :2]
    slot = jnp.arange(KP)
    placed = common.xy_dist(xy, goal_pose[:, :2]) <= PLACED_RADIUS
    pending = drag & ~placed
    d = common.xy_dist(goal_pose[:, None, :2], xy[None, :, :])        # [goal i, object j]
    blocks = active[None, :] & (slot[:, None] != slot[None, :]) & (d < BLOCK_RADIUS)
    blocked = drag & blocks.any(1)

    any_pending = pending.any()
    first_pending = jnp.argmax(pending)
    first_blocked = jnp.argmax(blocked)
    i = jnp.where(any_pending, first_pending, first_blocked)
    has_blocker = blocks[i].any()
    j = jnp.argmax(blocks[i])
    # A blocking dragged object goes straight to its own goal when that goal is clear.
    j_home = drag[j] & ~placed[j] & ~blocks[j].any()
    mover = jnp.where(has_blocker, j, i)
    to_goal = ~has_blocker | j_home
    free = self._free_spot(spec, obj, mover)
    dest = jnp.where(to_goal, goal_pose[mover, :2], free)
    turn = jnp.where(to_goal, min_turn(obj.yaw[mover], goal_pose[mover, 2],
                                       jnp.asarray(assets.SYMMETRY_ORDER)[spec.shape[mover]]), 0.0)
    goal_kind = jnp.where(restoring, TO_START, TO_TARGET)
    kind = jnp.where(to_goal, goal_kind, TO_FREE)
    return mover, dest, turn, kind

  def _free_spot(self, spec, obj, mover):
    """First candidate (the sampled park spot, then a grid) clear of every other object and every
    dragged object's target and start."""
    g = spec.goal
    cand = jnp.concatenate([g['park'][None], jnp.asarray(_FREE_GRID)], 0)
    others = spec.active[:KP] & (jnp.arange(KP) != mover)
    drag = g['dragged']
    far = lambda pts, on: jnp.all((common.xy_dist(cand[:, None], pts[None, :, :2]) >= FREE_RADIUS)
                                  | ~on[None], axis=1)
    ok = far(obj.pos, others) & far(g['target'], drag) & far(g['start'], drag)
    return cand[jnp.argmax(ok)]

  def oracle(self, spec, obj, progress) -> jax.Array:
    mover, dest, turn, _ = self.plan(spec, obj, progress)
    pick = obj.pos[mover, :2]
    return jnp.stack([pick[0], pick[1], 0.0, dest[0], dest[1], base.wrap_angle(turn)]).astype(jnp.float32)

  def subprompt(self, spec, obj, progress, length: int):
    mover, _, _, kind = self.plan(spec, obj, progress)
    images = {'obj': 1 + mover, 'scene': prompts.SCENE_BANK_INDEX}
    cases = [prompts.build(t, length, images=images) for t in SUBPROMPTS]
    return prompts.select(cases, kind)


REARRANGE = Rearrange(restore=False)
REARRANGE_THEN_RESTORE = Rearrange(restore=True)
TASKS = {t.name: t for t in (REARRANGE, REARRANGE_THEN_RESTORE)}


# ---- kinematic episodes (tests; the lead compares these with the physics) ---------------------------
def initial_obj_state(spec, num_pickable: int) -> base.ObjState:
  p = spec.init_pose[:num_pickable]
  pos = jnp.concatenate([p[:, :2], jnp.zeros_like(p[:, :1])], -1)
  return base.ObjState(pos=pos, yaw=p[:, 2], quat=base.yaw_quat(p[:, 2]))


def kinematic_episode(task, spec, num_steps: int, num_pickable: int):
  """One oracle episode on teleporting proxies (common.kinematic_pick_place), as the env would run it.

  Returns dict(success, failure, steps, obj, actions [num_steps, 6], sub_tokens [num_steps, Ls]).
  """
  active = spec.active[:num_pickable]

  def body(carry, _):
    obj, progress, done, success, failure, steps = carry
    action = task.oracle(spec, obj, progress)
    new_obj = common.kinematic_pick_place(obj, action, active)
    flags = task.monitor(spec, new_obj.pos, new_obj.quat)
    s, f, new_progress = task.check(spec, new_obj, progress, flags)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
    obj2 = keep(new_obj, obj)
    progress2 = keep(new_progress, progress)
    steps2 = steps + jnp.where(done, 0, 1)
    success2 = success | (~done & s)
    failure2 = jnp.where(done, failure, f)
    done2 = done | s | (f > 0)
    return (obj2, progress2, done2, success2, failure2, steps2), jnp.where(done, jnp.nan, action)

  obj0 = initial_obj_state(spec, num_pickable)
  carry0 = (obj0, task.init_progress(spec), jnp.bool_(False), jnp.bool_(False), jnp.int32(0),
            jnp.int32(0))
  (obj, progress, done, success, failure, steps), actions = jax.lax.scan(
      body, carry0, None, length=num_steps)
  failure = jnp.where(done, failure, base.FAILURE_INDEX['step_limit'])
  return dict(success=success, failure=failure, steps=steps, obj=obj, progress=progress,
              actions=actions)
