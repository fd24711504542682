"""The tabletop env in the MuJoCo Playground style: reset(key) -> State, step(state, action) -> State.

Both are pure, jittable, vmappable and unbatched inside. One primitive per step. An episode ends on
success, failure or the task's step limit; a step on a finished episode changes nothing. No state
lives outside the State pytree, so nothing leaks from one episode to the next.

Episode identity: `episode_key(task, level, split, seed, index)`. Train and eval splits fold in
different split ids, so their key streams are disjoint by construction; a test checks that the scenes
never coincide.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import zlib
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.tabletop import assets, config as envcfg, primitives, render, scene
from envs.tabletop.tasks import base

_ROOT_SEED = 20240613


def episode_key(task: str, level: str, split: str, seed, index):
  """The PRNG key of one episode: a pure function of (task, level, split, seed, index)."""
  if split not in assets.SPLITS:
    raise ValueError(f'split must be one of {assets.SPLITS}, got {split!r}')
  if level not in assets.LEVELS:
    raise ValueError(f'level must be one of {assets.LEVELS}, got {level!r}')
  key = jax.random.PRNGKey(_ROOT_SEED)
  key = jax.random.fold_in(key, zlib.crc32(task.encode()) & 0x7FFFFFFF)
  key = jax.random.fold_in(key, assets.LEVELS.index(level))
  key = jax.random.fold_in(key, 1000 + assets.SPLITS.index(split))
  key = jax.random.fold_in(key, seed)
  return jax.random.fold_in(key, index)


@struct.dataclass
class State:
  data: Any                 # mjx.Data
  spec: base.EpisodeSpec
  progress: jax.Array       # i32 [PROGRESS_SIZE]
  obs: dict                 # rgb u8 [V, H, W, 3], ids u8 [V, H, W]
  bank_images: jax.Array    # u8 [1 + K, V, H, W, 3]
  bank_mask: jax.Array      # bool [1 + K]
  reward: jax.Array         # f32 []: 1 on the step that succeeds
  done: jax.Array           # bool []
  info: dict                # success, failure, steps, clipped, refused, unsettled, flags, grasped


@dataclasses.dataclass(frozen=True, eq=False)
class TabletopEnv:
  """One task at one level. Hashable and static: jit closes over it."""
  cfg: Any
  task: Any
  fm: Any  # scene.FamilyModel

  @property
  def num_pickable(self) -> int:
    return envcfg.FAMILY_SLOTS[self.task.family]['pickable']

  @property
  def num_slots(self) -> int:
    s = envcfg.FAMILY_SLOTS[self.task.family]
    return s['pickable'] + s['fixture']

  @property
  def step_limit(self) -> int:
    return envcfg.STEP_LIMIT[self.cfg.task] + (envcfg.COMBO_EXTRA_STEPS if self.cfg.level == 'L3-combo' else 0)

  @property
  def max_oracle_steps(self) -> int:
    return envcfg.MAX_ORACLE_STEPS[self.cfg.task] + (
        envcfg.COMBO_EXTRA_STEPS if self.cfg.level == 'L3-combo' else 0)

  def _data0(self):
    return scene.make_data(self.fm)

  # ---- state access -------------------------------------------------------------------------
  def obj_state(self, state: State) -> base.ObjState:
    pos, quat = scene.read_state(self.fm, state.data)
    return base.ObjState(pos=pos, yaw=base.quat_yaw(quat), quat=quat)

  def draw(self, spec, pos, quat):
    rgb, ids = render.render(base.scene_of(spec, pos, quat, self.num_pickable), self.cfg)
    return {'rgb': rgb, 'ids': ids}

  def _bank(self, spec):
    kp = self.num_pickable
    goal_quat = base.yaw_quat(spec.scene_pose[:, 2])
    goal_pos = jnp.concatenate([spec.scene_pose[:, :2], jnp.zeros((kp, 1))], -1)
    goal_scene = base.scene_of(spec, goal_pos, goal_quat, kp).replace(active=spec.scene_active)
    goal_rgb, _ = render.render(goal_scene, self.cfg)
    init_pos = jnp.concatenate([spec.init_pose[:kp, :2], jnp.zeros((kp, 1))], -1)
    crops = render.render_crops(base.scene_of(spec, init_pos, base.yaw_quat(spec.init_pose[:kp, 2]), kp),
                                self.cfg)
    images = jnp.concatenate([goal_rgb[None], crops], 0)
    mask = jnp.concatenate([spec.scene_active.any()[None], spec.active], 0)
    return images, mask

  # ---- API ----------------------------------------------------------------------------------
  def reset(self, key) -> State:
    spec = self.task.sample(key, self.cfg.level, self.cfg)
    kp = self.num_pickable
    data = scene.set_poses(self.fm, self._data0(), spec.init_pose[:kp], spec.active[:kp])
    pos, quat = scene.read_state(self.fm, data)
    bank_images, bank_mask = self._bank(spec)
    info = {
        'success': jnp.bool_(False),
        'failure': jnp.where(spec.sampling_failed, base.FAILURE_INDEX['sampling_failed'], 0).astype(jnp.int32),
        'steps': jnp.int32(0),
        'clipped': jnp.bool_(False),
        'refused': jnp.bool_(False),
        'unsettled': jnp.bool_(False),
        'flags': jnp.zeros((base.NUM_MONITOR,), bool),
        'grasped': jnp.int32(-1),
    }
    return State(data=data, spec=spec, progress=self.task.init_progress(spec),
                 obs=self.draw(spec, pos, quat), bank_images=bank_images, bank_mask=bank_mask,
                 reward=jnp.float32(0), done=spec.sampling_failed, info=info)

  def milestones(self, state: State):
    """(reached i32 [], total i32 []) of the task's sub-goals (Task.milestones). A success counts as
    all of them, which is how the sub-goals no progress word records (a plain rearrange, an L3-combo
    instruction) are counted. reached == total without success is possible: every object in the
    base with a distractor there too."""
    reached, total = self.task.milestones(state.spec, state.progress)
    return jnp.where(state.info['success'], total, jnp.minimum(reached, total)).astype(jnp.int32), total

  def step(self, state: State, action) -> State:
    action = jnp.asarray(action, jnp.float32).reshape(6)
    action, clipped, refused = clip_action(action)
    spec = state.spec
    kp = self.num_pickable
    active = spec.active[:kp]
    run = primitives.push if self.task.primitive == 'push' else primitives.pick_place
    monitor = lambda pos, quat: self.task.monitor(spec, pos, quat)
    data, pinfo = run(self.fm, state.data, action, active, monitor, self.cfg)
    data = jax.tree.map(lambda new, old: jnp.where(refused, old, new), data, state.data)
    obj = self.obj_state(state.replace(data=data))
    flags = jnp.where(refused, False, pinfo.flags)
    success, failure, progress = self.task.check(spec, obj, state.progress, flags)
    steps = state.info['steps'] + 1
    out_of_steps = ~success & (failure == 0) & (steps >= self.step_limit)
    failure = jnp.where(out_of_steps, base.FAILURE_INDEX['step_limit'], failure).astype(jnp.int32)
    info = {
        'success': success, 'failure': failure, 'steps': steps, 'clipped': clipped, 'refused': refused,
        'unsettled': pinfo.unsettled & ~refused, 'flags': flags, 'grasped': pinfo.grasped,
    }
    new = State(data=data, spec=spec, progress=progress, obs=self.draw(spec, obj.pos, obj.quat),
                bank_images=state.bank_images, bank_mask=state.bank_mask,
                reward=success.astype(jnp.float32), done=success | (failure > 0), info=info)
    # A finished episode stays as it is (the batch keeps stepping in lockstep).
    return jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state, new)


def clip_action(action):
  """Clip to the workspace and wrap yaws; refuse (no-op) non-finite actions. Returns (a, clipped, refused)."""
  refused = ~jnp.all(jnp.isfinite(action))
  safe = jnp.where(jnp.isfinite(action), action, 0.0)
  (x0, x1), (y0, y1) = assets.WORKSPACE_X, assets.WORKSPACE_Y
  lo = jnp.array([x0, y0, -jnp.inf, x0, y0, -jnp.inf])
  hi = jnp.array([x1, y1, jnp.inf, x1, y1, jnp.inf])
  clipped_a = jnp.clip(safe, lo, hi)
  clipped = ~refused & jnp.any(clipped_a != safe)
  clipped_a = clipped_a.at[jnp.array([2, 5])].set(base.wrap_angle(clipped_a[jnp.array([2, 5])]))
  return clipped_a, clipped, refused


def make_env(task: str = 'rearrange', level: str = 'L1', cfg=None) -> TabletopEnv:
  from envs.tabletop.tasks import registry
  cfg = cfg if cfg is not None else envcfg.env_config(task, level)
  cfg = cfg.copy_and_resolve_references()
  cfg.task, cfg.level = task, level
  envcfg.validate_env_config(cfg)
  cfg.lock()
  t = registry.get_task(task, level)
  return TabletopEnv(cfg=_Frozen(cfg), task=t, fm=_family_model(t.family, cfg.physics.to_json()))


@functools.lru_cache(maxsize=None)
def _family_model(family: str, physics_json: str):
  # One model per (family, physics settings): every task of a family shares its compiled step.
  import ml_collections
  cfg = ml_collections.ConfigDict({'physics': json.loads(physics_json)})
  return scene.build_family_model(family, cfg)


class _Frozen:
  """A hashable read-only view of a ConfigDict (jit needs static arguments to be hashable)."""

  def __init__(self, cfg):
    object.__setattr__(self, '_cfg', cfg)
    object.__setattr__(self, '_key', envcfg.env_config_hash(cfg))

  def __getattr__(self, name):
    return getattr(self._cfg, name)

  def __getitem__(self, name):
    return self._cfg[name]

  def __setattr__(self, name, value):
    raise AttributeError('env config is frozen')

  def __hash__(self):
    return hash(self._key)

  def __eq__(self, other):
    return isinstance(other, _Frozen) and other._key == self._key

  def to_config_dict(self):
    return self._cfg
