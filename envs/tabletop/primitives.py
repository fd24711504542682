"""The two motion primitives: suction pick-place and spatula push.

Each primitive is one fixed-length lax.scan of mjx.step. The tool (a mocap body) follows a trajectory
that is a pure function of the step index, planned once before the scan from the objects' proxy boxes:
minimum-jerk segments between waypoints, so the tool starts and stops every segment at rest and carried
or pushed objects are never jerked. The last part of every scan is a settling phase, so the keyframe
taken after it sees objects at rest.

Action convention (tasks/base.py): f32 [6] = (x0, y0, yaw0, x1, y1, yaw1). The env clips actions to the
workspace before calling these.
"""
from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from envs.tabletop import assets, linalg, scene
from envs.tabletop.tasks.base import quat_yaw, wrap_angle, yaw_quat

MonitorFn = Callable[[jax.Array, jax.Array], jax.Array]

# Suction motion (metres). The carried object's lowest point clears every other object's top by
# CARRY_CLEARANCE and is never lower than CARRY_MIN_Z while travelling.
HOVER = 0.05
CARRY_MIN_Z = 0.12
CARRY_CLEARANCE = 0.03
PLACE_GAP = 0.001        # release this far above the support: no pressing into what is below
# Phase boundaries as fractions of the primitive's steps (segments between consecutive waypoints).
_PP_KNOTS = (0.0, 0.04, 0.16, 0.50, 0.62, 0.68, 0.74, 1.0)
_PP_GRASP_KNOT, _PP_RELEASE_KNOT = 1, 5

# Spatula motion (VIMA): start 0.02 m behind pose0, stop 0.05 m short of pose1.
PUSH_BEHIND = assets.SPATULA['start_back']
PUSH_SHORT = assets.SPATULA['stop_short']
_PUSH_KNOTS = (0.0, 0.04, 0.66, 1.0)   # rest at the start, stroke, then released blocks settle
_PUSH_RELEASE_KNOT = 2
_PUSH_GRAB_TOL = 0.003   # a block this close in front of a pusher counts as reached
_PUSH_TOOL_Z = 0.05      # height of the (non-colliding) weld anchor; only its xy and yaw matter

# Footprints closer than this do not count as overlapping (objects merely touching side by side).
_OVERLAP_EPS = 0.002


@struct.dataclass
class PrimInfo:
  grasped: jax.Array     # i32 [] slot picked by the suction, -1 none (always -1 for push)
  flags: jax.Array       # bool [M] monitor_fn OR-accumulated over every physics step
  max_speed: jax.Array   # f32 [] fastest active object at the end (point-speed bound, m/s)
  unsettled: jax.Array   # bool [] max_speed > cfg.physics.settle_speed
  steps: jax.Array       # i32 [] physics steps run


# ---------------------------------------------------------------- small quaternion / box geometry


def physics_step(mx, data):
  """One mjx.step; on a CPU backend traced with plain-JAX Cholesky (envs/tabletop/linalg.py: jaxlib
  0.10's batched LAPACK Cholesky can deadlock XLA:CPU's thread pool)."""
  with linalg.cpu_safe():
    return mjx.step(mx, data)

def _quat_mul(a, b):
  aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
  bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
  return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                    aw * bx + ax * bw + ay * bz - az * by,
                    aw * by - ax * bz + ay * bw + az * bx,
                    aw * bz + ax * by - ay * bx + az * bw], -1)


def _quat_conj(q):
  return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_rotate(q, v):
  qv = jnp.concatenate([jnp.zeros_like(v[..., :1]), v], -1)
  return _quat_mul(_quat_mul(q, qv), _quat_conj(q))[..., 1:]


def _rot2(yaw, v):
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _box_z_range(fm: scene.FamilyModel, pos, quat):
  """(bottom, top) f32 [Kp] lowest and highest corner of each proxy box (tilted boxes included)."""
  h = jnp.asarray(fm.half_extents)                                   # [Kp, 3]
  signs = jnp.asarray(np.array(np.meshgrid([-1, 1], [-1, 1], [0, 1])).reshape(3, -1).T, jnp.float32)
  local = signs[None] * jnp.concatenate([h[:, :2], 2 * h[:, 2:]], -1)[:, None]   # [Kp, 8, 3]
  z = jax.vmap(lambda q, c: _quat_rotate(q[None], c)[:, 2])(quat, local) + pos[:, 2:3]
  return z.min(-1), z.max(-1)


def _contains(centre, yaw, half, point):
  """bool: the point (xy) lies in the rectangle footprint."""
  local = _rot2(-yaw, point - centre)
  return jnp.all(jnp.abs(local) <= half)


def _overlaps(c1, yaw1, h1, c2, yaw2, h2):
  """bool: two rotated rectangles overlap by more than _OVERLAP_EPS (separating-axis test)."""
  def axes(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, s], [-s, c]])
  a1, a2 = axes(yaw1), axes(yaw2)
  all_axes = jnp.concatenate([a1, a2], 0)                            # [4, 2]
  r1 = jnp.abs(all_axes @ a1.T) @ h1
  r2 = jnp.abs(all_axes @ a2.T) @ h2
  dist = jnp.abs(all_axes @ (c2 - c1))
  return jnp.all(dist < r1 + r2 - _OVERLAP_EPS)


def _min_jerk(u):
  u = jnp.clip(u, 0.0, 1.0)
  return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _trajectory(knots: np.ndarray, waypoints: jax.Array, num_steps: int) -> jax.Array:
  """f32 [num_steps + 1, D]: the tool pose at each step index, min-jerk between waypoints."""
  t = np.arange(num_steps + 1)
  seg = np.clip(np.searchsorted(knots, t, side='right') - 1, 0, len(knots) - 2)
  u = (t - knots[seg]) / np.maximum(knots[seg + 1] - knots[seg], 1)
  s = _min_jerk(jnp.asarray(u, jnp.float32))[:, None]
  return waypoints[seg] + s * (waypoints[seg + 1] - waypoints[seg])


def _knot_steps(fracs, num_steps: int) -> np.ndarray:
  return np.round(np.asarray(fracs) * num_steps).astype(np.int64)


# ---------------------------------------------------------------- the physics loop shared by both

def _run(fm: scene.FamilyModel, data: mjx.Data, active, monitor_fn: MonitorFn, tool_mocap: int,
         traj: jax.Array, target, grasp_step: int, release_step: int):
  """Steps the physics along a tool trajectory [T + 1, 4] (x, y, z, yaw). Returns (data, flags).

  If target >= 0, the weld of that slot switches on at grasp_step with the relative pose of that
  moment (no snap), and every weld switches off at release_step.
  """
  num_steps = traj.shape[0] - 1
  pos0, quat0 = scene.read_state(fm, data)
  flags0 = jnp.zeros_like(jax.eval_shape(monitor_fn, pos0, quat0), dtype=bool)
  weld_eq = jnp.asarray(fm.weld_eq)
  welds = jnp.arange(fm.num_pickable) == target                        # all False when target < 0

  def body(carry, xs):
    data, eq_data, flags = carry
    i, pose = xs
    data = data.replace(mocap_pos=data.mocap_pos.at[tool_mocap].set(pose[:3]),
                        mocap_quat=data.mocap_quat.at[tool_mocap].set(yaw_quat(pose[3])))
    # Relative pose of every pickable w.r.t. the tool right now (weld: body1 = tool, body2 = object).
    obj_pos, obj_quat = scene.read_state(fm, data)
    tool_q = yaw_quat(pose[3])
    relpos = _quat_rotate(_quat_conj(tool_q)[None], obj_pos - pose[None, :3])
    relquat = _quat_mul(_quat_conj(tool_q)[None], obj_quat)
    grasp_now = i == grasp_step
    new_rows = eq_data[weld_eq].at[:, 3:6].set(relpos).at[:, 6:10].set(relquat)
    eq_data = eq_data.at[weld_eq].set(jnp.where(grasp_now, new_rows, eq_data[weld_eq]))
    eq_active = data.eq_active.at[weld_eq].set(
        jnp.where(grasp_now, welds, data.eq_active[weld_eq]))
    eq_active = eq_active.at[weld_eq].set(eq_active[weld_eq] & (i != release_step))
    data = data.replace(eq_active=eq_active)
    data = physics_step(fm.mx.replace(eq_data=eq_data), data)
    data = scene.pin_parked(fm, data, active)
    flags = flags | monitor_fn(*scene.read_state(fm, data))
    return (data, eq_data, flags), None

  eq_data0 = jnp.asarray(fm.mx.eq_data).astype(jnp.float32)
  # suction welds: anchor at the object origin, full torque
  eq_data0 = eq_data0.at[weld_eq, 0:3].set(0.0).at[weld_eq, 10].set(1.0)
  xs = (jnp.arange(num_steps), traj[1:])
  (data, _, flags), _ = jax.lax.scan(body, (data, eq_data0, flags0), xs)
  return scene.park_tools(fm, data), flags


def _info(fm, data, active, flags, grasped, num_steps, cfg) -> PrimInfo:
  speed = scene.max_speed(fm, data, active)
  return PrimInfo(grasped=jnp.asarray(grasped, jnp.int32), flags=flags, max_speed=speed,
                  unsettled=speed > cfg.physics.settle_speed,
                  steps=jnp.asarray(num_steps, jnp.int32))


# ---------------------------------------------------------------- suction pick-place

def plan_pick_place(fm: scene.FamilyModel, pos, quat, active, action, num_steps: int):
  """(target i32, trajectory f32 [T + 1, 4]) from the objects' proxy boxes and the action."""
  x0y0, yaw0, x1y1 = action[0:2], action[2], action[3:5]
  dyaw = wrap_angle(action[5] - yaw0)
  half = jnp.asarray(fm.half_extents)
  bottom, top = _box_z_range(fm, pos, quat)
  yaw = quat_yaw(quat)
  kp = fm.num_pickable

  # Grasp: the topmost active box whose footprint contains the pick point.
  hit = active & jax.vmap(_contains, (0, 0, 0, None))(pos[:, :2], yaw, half[:, :2], x0y0)
  target = jnp.where(hit.any(), jnp.argmax(jnp.where(hit, top, -jnp.inf)), -1)
  grasped = target >= 0
  t = jnp.maximum(target, 0)
  z_pick = jnp.where(grasped, top[t], 0.0)
  hang = jnp.where(grasped, top[t] - bottom[t], 0.0)   # tool height above the carried object's bottom

  others = active & (jnp.arange(kp) != target)
  highest_other = jnp.max(jnp.where(others, top, 0.0))
  z_carry = jnp.maximum(CARRY_MIN_Z, highest_other + CARRY_CLEARANCE) + hang

  # Where the carried footprint lands: the object turns by dyaw about the suction axis.
  c_place = x1y1 + _rot2(dyaw, pos[t, :2] - x0y0)
  under = others & jax.vmap(_overlaps, (None, None, None, 0, 0, 0))(
      c_place, yaw[t] + dyaw, half[t, :2], pos[:, :2], yaw, half[:, :2])
  support = jnp.where(grasped, jnp.max(jnp.where(under, top, 0.0)), 0.0)
  z_place = support + hang + PLACE_GAP

  yaw1 = yaw0 + dyaw
  wp = lambda xy, z, a: jnp.stack([xy[0], xy[1], z, a])
  waypoints = jnp.stack([
      wp(x0y0, z_pick + HOVER, yaw0), wp(x0y0, z_pick, yaw0), wp(x0y0, z_carry, yaw0),
      wp(x1y1, z_carry, yaw1), wp(x1y1, z_place, yaw1), wp(x1y1, z_place, yaw1),
      wp(x1y1, z_place + HOVER, yaw1), wp(x1y1, z_place + HOVER, yaw1)])
  return target.astype(jnp.int32), _trajectory(_knot_steps(_PP_KNOTS, num_steps), waypoints,
                                               num_steps)


def pick_place(fm: scene.FamilyModel, data: mjx.Data, action: jax.Array, active: jax.Array,
               monitor_fn: MonitorFn, cfg) -> tuple[mjx.Data, PrimInfo]:
  """Suction pick-place (VIMA semantics). action f32 [6]; active bool [Kp]."""
  chex.assert_shape(action, (6,))
  chex.assert_shape(active, (fm.num_pickable,))
  num_steps = int(cfg.physics.pick_place_steps)
  action = jnp.asarray(action, jnp.float32)
  pos, quat = scene.read_state(fm, data)
  target, traj = plan_pick_place(fm, pos, quat, active, action, num_steps)
  knots = _knot_steps(_PP_KNOTS, num_steps)
  data, flags = _run(fm, data, active, monitor_fn, fm.suction_mocap, traj, target,
                     int(knots[_PP_GRASP_KNOT]), int(knots[_PP_RELEASE_KNOT]))
  return data, _info(fm, data, active, flags, target, num_steps, cfg)


# ---------------------------------------------------------------- spatula push

def plan_push(action, num_steps: int):
  """(face f32 [T + 1, 2], direction f32 [2], yaw f32 []): where the plate's pushing face is at each step.

  VIMA semantics: the face starts PUSH_BEHIND behind pose0 and stops PUSH_SHORT short of pose1 (never
  moving backwards), min-jerk along the straight line.
  """
  p0, p1 = action[0:2], action[3:5]
  delta = p1 - p0
  length = jnp.linalg.norm(delta)
  direction = jnp.where(length > 1e-6, delta / jnp.maximum(length, 1e-6), jnp.array([1.0, 0.0]))
  start = p0 - PUSH_BEHIND * direction
  travel = jnp.maximum(length - PUSH_SHORT + PUSH_BEHIND, 0.0)
  end = start + travel * direction
  waypoints = jnp.stack([start, start, end, end])
  face = _trajectory(_knot_steps(_PUSH_KNOTS, num_steps), waypoints, num_steps)
  return face, direction, jnp.arctan2(direction[1], direction[0])


def _reached(face, direction, pos, half, carried, plate_half_width):
  """bool [Kp]: blocks the moving front reaches now (the plate's face, or a carried block's front)."""
  perp = jnp.array([-direction[1], direction[0]])
  # pushers: the plate (face point, half width) and every carried block (its front face, its half)
  fronts = jnp.concatenate([face[None], pos[:, :2] + half[:, :1] * direction[None]], 0)
  widths = jnp.concatenate([jnp.array([plate_half_width]), half[:, 0]], 0)
  is_pusher = jnp.concatenate([jnp.array([True]), carried], 0)
  rel = pos[None, :, :2] - fronts[:, None, :]                       # [1 + Kp, Kp, 2]
  ahead = rel @ direction                                           # distance in front of the pusher
  side = jnp.abs(rel @ perp)
  hit = ((ahead >= -_PUSH_GRAB_TOL) & (ahead <= half[None, :, 0] + _PUSH_GRAB_TOL)
         & (side < widths[:, None] + half[None, :, 0]) & is_pusher[:, None])
  return hit.any(0)


def push(fm: scene.FamilyModel, data: mjx.Data, action: jax.Array, active: jax.Array,
         monitor_fn: MonitorFn, cfg) -> tuple[mjx.Data, PrimInfo]:
  """Spatula push from pose0 towards pose1 (yaw0 / yaw1 ignored). action f32 [6]; active bool [Kp].

  The plate is kinematic and is not simulated as a contact body: MJX contact with a moving plate
  kicked the light 0.03 m cubes into the air. Instead, every block the plate's face reaches (or that a
  carried block reaches) is welded to the suction mocap, which follows the face, with its relative pose
  at that moment, so it is carried flush in front of the plate, upright, at the plate's speed; at the
  end of the stroke every weld is released and the blocks settle. The physics still runs at every step
  (blocks rest on the table and collide with the blocks that are not carried), and monitor_fn sees
  every step of the motion.
  """
  chex.assert_shape(action, (6,))
  chex.assert_shape(active, (fm.num_pickable,))
  num_steps = int(cfg.physics.push_steps)
  action = jnp.asarray(action, jnp.float32)
  face, direction, yaw = plan_push(action, num_steps)
  release_step = int(_knot_steps(_PUSH_KNOTS, num_steps)[_PUSH_RELEASE_KNOT])
  half = jnp.asarray(fm.half_extents)
  weld_eq = jnp.asarray(fm.weld_eq)
  tool_q = yaw_quat(yaw)
  pos0, quat0 = scene.read_state(fm, data)
  flags0 = jnp.zeros_like(jax.eval_shape(monitor_fn, pos0, quat0), dtype=bool)
  eq_data0 = jnp.asarray(fm.mx.eq_data).astype(jnp.float32)
  eq_data0 = eq_data0.at[weld_eq, 0:3].set(0.0).at[weld_eq, 10].set(1.0)

  def body(carry, xs):
    data, eq_data, carried, flags = carry
    i, f = xs
    tool = jnp.concatenate([f, jnp.array([_PUSH_TOOL_Z])])
    data = data.replace(mocap_pos=data.mocap_pos.at[fm.suction_mocap].set(tool),
                        mocap_quat=data.mocap_quat.at[fm.suction_mocap].set(tool_q))
    pos, quat = scene.read_state(fm, data)
    stroke = i < release_step
    new = active & ~carried & stroke & _reached(f, direction, pos, half, carried, scene.SPATULA_HALF_WIDTH)
    relpos = _quat_rotate(_quat_conj(tool_q)[None], pos - tool[None])
    relquat = _quat_mul(_quat_conj(tool_q)[None], quat)
    rows = eq_data[weld_eq].at[:, 3:6].set(relpos).at[:, 6:10].set(relquat)
    eq_data = eq_data.at[weld_eq].set(jnp.where(new[:, None], rows, eq_data[weld_eq]))
    carried = (carried | new) & stroke
    data = data.replace(eq_active=data.eq_active.at[weld_eq].set(carried))
    data = physics_step(fm.mx.replace(eq_data=eq_data), data)
    data = scene.pin_parked(fm, data, active)
    flags = flags | monitor_fn(*scene.read_state(fm, data))
    return (data, eq_data, carried, flags), None

  carried0 = jnp.zeros((fm.num_pickable,), bool)
  xs = (jnp.arange(num_steps), face[1:])
  (data, _, _, flags), _ = jax.lax.scan(body, (data, eq_data0, carried0, flags0), xs)
  data = scene.park_tools(fm, data)
  return data, _info(fm, data, active, flags, -1, num_steps, cfg)
