"""What every task provides, and the arrays it exchanges with the env.

Slots: K = Kp + Kf per family (config.FAMILY_SLOTS). Slots 0..Kp-1 are pickable free bodies (physics),
slots Kp..K-1 are fixtures (kinematic, drawn only). All arrays are fixed-shape per family, so one
compiled physics step and renderer serve the whole family.

Every function of a task is pure JAX, unbatched (vmapped outside), jittable.

Action convention (oracle, policy, dataset alike): float32 [6] = (x0, y0, yaw0, x1, y1, yaw1), metres and
radians in the world frame. For pick-place, yaw0 / yaw1 are the suction's absolute yaw at pick and at
place, so the object turns by yaw1 - yaw0. For push (sweep tasks), pose0 is the push start and pose1 its
end; the spatula's yaw follows the push direction and yaw0 / yaw1 are ignored (oracles write 0).
"""
from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

# Failure reasons (info['failure']); 0 = none. Keep codes stable: they are stored in datasets.
FAILURES = (
    'none',
    'out_of_workspace',     # an object left the workspace (checked at every physics step)
    'wrong_order',          # a later goal met before an earlier one
    'distractor_in_goal',   # a distractor where a goal wants only targets
    'constraint_touched',   # an object touched the line it must not touch
    'constraint_crossed',   # a swept object crossed the line it must not exceed
    'too_many_in_zone',     # more objects than asked got into the zone
    'neighbor_first',       # manipulate_old_neighbor: the neighbour was placed before the dragged object
    'step_limit',           # the episode ran out of steps (set by the env)
    'sampling_failed',      # the scene sampler ran out of its placement budget
    'oracle_unfinished',    # an oracle rollout's fixed number of steps ended before the task did
)
FAILURE_INDEX = {n: i for i, n in enumerate(FAILURES)}

# Per-physics-step monitor flags (OR-accumulated over a primitive by the env, then given to check).
MONITOR_FLAGS = ('out_of_workspace', 'line_touched', 'line_crossed', 'zone_entered')
NUM_MONITOR = len(MONITOR_FLAGS)
PROGRESS_SIZE = 8  # int32 words of task-specific progress state


@struct.dataclass
class Scene:
  """What the renderer draws. K slots, pickables first."""
  pos: jax.Array      # f32 [K, 3] world position of each slot's body frame (bottom centre of the object)
  quat: jax.Array     # f32 [K, 4] orientation, wxyz (MuJoCo convention)
  shape: jax.Array    # i32 [K]   index into assets.SHAPES
  texture: jax.Array  # i32 [K]   index into assets.TEXTURES
  scale: jax.Array    # f32 [K, 3] per-axis scale of the shape's geometry (1 = the shape's own size)
  active: jax.Array   # bool [K]  False: not drawn (unused slot)


@struct.dataclass
class EpisodeSpec:
  """An episode, as sampled: a pure function of (task, level, split, index)."""
  shape: jax.Array          # i32 [K]
  texture: jax.Array        # i32 [K]
  scale: jax.Array          # f32 [K, 3]
  active: jax.Array         # bool [K]
  init_pose: jax.Array      # f32 [K, 3] (x, y, yaw): pickables' start, fixtures' fixed pose
  prompt_tokens: jax.Array  # i32 [L]
  prompt_img_ref: jax.Array  # i32 [L] bank index or -1 (see prompts.py)
  prompt_mask: jax.Array    # bool [L]
  scene_pose: jax.Array     # f32 [Kp, 3] pose of each pickable in the goal-scene image (bank 0)
  scene_active: jax.Array   # bool [K] slots drawn in the goal-scene image; all False: no scene image
  goal: dict[str, jax.Array]  # task-specific fixed-shape arrays (targets, order, zone, ...)
  sampling_failed: jax.Array  # bool []: the placement budget ran out (episode still valid-shaped)
  sampling_tries: jax.Array   # i32 []: placement tries used


@struct.dataclass
class ObjState:
  """Pickables' state after a primitive, read from physics."""
  pos: jax.Array   # f32 [Kp, 3]
  yaw: jax.Array   # f32 [Kp]
  quat: jax.Array  # f32 [Kp, 4]


class Task(Protocol):
  name: str
  family: str
  primitive: str  # 'pick_place' or 'push'
  # The goal is met whatever order its equally worded steps take (same_texture's two objects): the oracle
  # breaks the tie by goal['tie_order'] (slot order unless a rollout shuffles it, shuffle_ties), an
  # arbitrary choice a learned step selector need not copy (selector.allowed_first_objects).
  order_free: bool

  def sample(self, key: jax.Array, level: str, cfg) -> EpisodeSpec:
    """Scene, goals and prompt. Rejection sampling stays inside, with cfg.placement_tries per object."""

  def init_progress(self, spec: EpisodeSpec) -> jax.Array:
    """i32 [PROGRESS_SIZE] progress state at reset."""

  def oracle(self, spec: EpisodeSpec, obj: ObjState, progress: jax.Array) -> jax.Array:
    """f32 [6] the expert's next primitive, re-planned from the current state (reactive)."""

  def subprompt(self, spec: EpisodeSpec, obj: ObjState, progress: jax.Array, length: int):
    """(tokens, img_ref, mask) [length]: the privileged step-wise instruction for the oracle's next step."""

  def check(self, spec: EpisodeSpec, obj: ObjState, progress: jax.Array, flags: jax.Array):
    """After a primitive: (success bool, failure i32, new progress). flags: bool [NUM_MONITOR]."""

  def monitor(self, spec: EpisodeSpec, pos: jax.Array, quat: jax.Array) -> jax.Array:
    """bool [NUM_MONITOR] at one physics step, from pickables' positions [Kp, 3] and quats [Kp, 4]."""

  def milestones(self, spec: EpisodeSpec, progress: jax.Array):
    """(reached i32 [], total i32 []): the task's countable sub-goals that `progress` records as met
    (rearrange_then_restore: the two phases; the reasoning tasks: objects in the base or stages of the
    order; the sweeps: blocks in the zone). The env's `milestones` counts a success as all of them, so a
    task leaves out the ones its progress does not record (an L3-combo instruction, a plain rearrange).
    Partial credit for reading failures, never a success criterion."""


def yaw_quat(yaw):
  """wxyz quaternion of a rotation about z."""
  h = 0.5 * yaw
  return jnp.stack([jnp.cos(h), jnp.zeros_like(h), jnp.zeros_like(h), jnp.sin(h)], -1)


def quat_yaw(q):
  """Yaw of a wxyz quaternion (rotation about world z of its x axis)."""
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_angle(a):
  return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def first_in_order(mask, order):
  """i32 []: the slot of `mask`'s True entries that `order` (i32, a permutation) ranks first; 0 when
  none is True. With order = arange, the first True slot (jnp.argmax(mask))."""
  return jnp.where(mask.any(), jnp.argmin(jnp.where(mask, order, order.shape[0])), 0).astype(jnp.int32)


def yaw_error(a, b, symmetry_order):
  """|a - b| modulo the shape's symmetry (order 0 = continuous: always 0)."""
  order = jnp.maximum(symmetry_order, 1)
  period = 2 * jnp.pi / order
  d = jnp.abs((a - b + 0.5 * period) % period - 0.5 * period)
  return jnp.where(symmetry_order == 0, 0.0, d)


def scene_of(spec: EpisodeSpec, obj_pos, obj_quat, num_pickable: int) -> Scene:
  """The Scene to draw: pickables from physics, fixtures at their fixed pose."""
  fix = spec.init_pose[num_pickable:]
  fix_pos = jnp.concatenate([fix[:, :2], jnp.zeros_like(fix[:, :1])], -1)
  pos = jnp.concatenate([obj_pos, fix_pos], 0)
  quat = jnp.concatenate([obj_quat, yaw_quat(fix[:, 2])], 0)
  return Scene(pos=pos, quat=quat, shape=spec.shape, texture=spec.texture, scale=spec.scale,
               active=spec.active)


TaskLike = Any
