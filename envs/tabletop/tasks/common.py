"""Sampling and geometry helpers shared by the task families (pure JAX, unbatched)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets
from envs.tabletop.tasks import base

# Clearance radius of an object's footprint for collision-free placement (the proxy box's half
# diagonal, plus a small gap so that suction never picks two objects at once).
PICKABLE_RADIUS = float(np.hypot(assets.PICKABLE_HALF, assets.PICKABLE_HALF)) + 0.005
SMALL_BLOCK_RADIUS = float(np.hypot(0.5, 0.5) * assets.SMALL_BLOCK_SIDE) + 0.005
# Keep object centres this far inside the workspace edge so that no part of them pokes outside.
EDGE_MARGIN = assets.PICKABLE_HALF * 1.5


def workspace_region(margin: float = EDGE_MARGIN):
  (x0, x1), (y0, y1) = assets.WORKSPACE_X, assets.WORKSPACE_Y
  return jnp.array([x0 + margin, x1 - margin, y0 + margin, y1 - margin], jnp.float32)


def sample_distinct_pairs(key, allowed, n: int, distinct_shapes: bool = True,
                          distinct_textures: bool = False, exclude_shape=None, exclude_texture=None):
  """n (shape, texture) pairs drawn from the bool [S, T] `allowed` matrix, all pairs distinct.

  distinct_shapes / distinct_textures: also forbid repeating a shape / a texture. exclude_*: bool [S] /
  [T] masks that are never drawn. Returns (shape i32 [n], texture i32 [n], ok bool []) where ok is
  False if the matrix ran out of admissible pairs.
  """
  allowed = jnp.asarray(allowed)
  if exclude_shape is not None:
    allowed = allowed & ~exclude_shape[:, None]
  if exclude_texture is not None:
    allowed = allowed & ~exclude_texture[None, :]
  num_t = allowed.shape[1]
  shapes, textures, ok = [], [], jnp.bool_(True)
  for k in jax.random.split(key, n):
    flat = allowed.reshape(-1)
    logits = jnp.where(flat, 0.0, -jnp.inf)
    idx = jax.random.categorical(k, logits)
    ok = ok & flat.any()
    s, t = idx // num_t, idx % num_t
    shapes.append(s); textures.append(t)
    allowed = allowed.at[s, t].set(False)
    if distinct_shapes:
      allowed = allowed.at[s, :].set(False)
    if distinct_textures:
      allowed = allowed.at[:, t].set(False)
  return jnp.stack(shapes).astype(jnp.int32), jnp.stack(textures).astype(jnp.int32), ok


def sample_texture(key, allowed_row, exclude=None):
  """One texture index with allowed_row[t] True (and not exclude[t])."""
  m = allowed_row if exclude is None else allowed_row & ~exclude
  return jax.random.categorical(key, jnp.where(m, 0.0, -jnp.inf)).astype(jnp.int32), m.any()


def sample_placements(key, radius, region, tries: int, placed_xy=None, placed_r=None):
  """Collision-free xy for objects of the given clearance radii, one after another.

  radius: f32 [n]; region: [xmin, xmax, ymin, ymax] for the centres; placed_xy [M, 2] / placed_r [M]:
  obstacles already there. Each object draws `tries` candidates at once and keeps the first valid one
  (fixed budget, no loop of unknown length). Returns (xy f32 [n, 2], failed bool [], tries_used i32 []):
  on failure the object keeps its last candidate and `failed` says so; the caller counts it.
  """
  radius = jnp.asarray(radius, jnp.float32)
  n = radius.shape[0]
  if placed_xy is None:
    placed_xy = jnp.zeros((0, 2), jnp.float32)
    placed_r = jnp.zeros((0,), jnp.float32)
  xy_all = jnp.concatenate([placed_xy, jnp.full((n, 2), 1e3, jnp.float32)], 0)
  r_all = jnp.concatenate([placed_r, jnp.zeros((n,), jnp.float32)], 0)
  m0 = placed_xy.shape[0]
  failed, used = jnp.bool_(False), jnp.int32(0)
  for i, k in enumerate(jax.random.split(key, n)):
    u = jax.random.uniform(k, (tries, 2))
    cand = jnp.stack([region[0] + u[:, 0] * (region[1] - region[0]),
                      region[2] + u[:, 1] * (region[3] - region[2])], -1)
    d = jnp.linalg.norm(cand[:, None, :] - xy_all[None, :, :], axis=-1)
    valid = jnp.all(d >= radius[i] + r_all[None, :], axis=1)
    first = jnp.argmax(valid)
    any_valid = valid.any()
    pick = jnp.where(any_valid, first, tries - 1)
    xy_all = xy_all.at[m0 + i].set(cand[pick])
    r_all = r_all.at[m0 + i].set(radius[i])
    failed = failed | ~any_valid
    used = used + jnp.where(any_valid, first + 1, tries)
  return xy_all[m0:], failed, used


def random_yaw(key, shape=()):
  return jax.random.uniform(key, shape, minval=-jnp.pi, maxval=jnp.pi)


def in_workspace(xy, margin: float = 0.0):
  (x0, x1), (y0, y1) = assets.WORKSPACE_X, assets.WORKSPACE_Y
  return ((xy[..., 0] >= x0 - margin) & (xy[..., 0] <= x1 + margin) &
          (xy[..., 1] >= y0 - margin) & (xy[..., 1] <= y1 + margin))


def xy_dist(a, b):
  return jnp.linalg.norm(a[..., :2] - b[..., :2], axis=-1)


def out_of_workspace_flag(pos, active):
  """Monitor flag: an active object's centre is outside the workspace (or fell off the table)."""
  outside = ~in_workspace(pos[:, :2]) | (pos[:, 2] < -0.05)
  return jnp.any(outside & active)


def kinematic_pick_place(obj: base.ObjState, action, active, half=assets.PICKABLE_HALF,
                         height=assets.PICKABLE_HEIGHT) -> base.ObjState:
  """Teleport semantics of a suction pick-place on the collision proxies (tests and planning only).

  Picks the topmost active object whose (rotated) box footprint contains pose0 and puts it at pose1,
  on top of whatever box lies there, turned by yaw1 - yaw0.
  """
  def contains(xy):
    d = xy[None, :] - obj.pos[:, :2]
    c, s = jnp.cos(obj.yaw), jnp.sin(obj.yaw)
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (jnp.abs(lx) <= half) & (jnp.abs(ly) <= half) & active

  under = contains(action[:2])
  top = jnp.where(under, obj.pos[:, 2] + height, -jnp.inf)
  k = jnp.argmax(top)
  grasped = under.any()
  below = contains(action[3:5]) & (jnp.arange(obj.pos.shape[0]) != k)
  z = jnp.max(jnp.where(below, obj.pos[:, 2] + height, 0.0))
  new_yaw = base.wrap_angle(obj.yaw[k] + action[5] - action[2])
  pos = obj.pos.at[k].set(jnp.array([action[3], action[4], z]))
  yaw = obj.yaw.at[k].set(new_yaw)
  pos = jnp.where(grasped, pos, obj.pos)
  yaw = jnp.where(grasped, yaw, obj.yaw)
  return base.ObjState(pos=pos, yaw=yaw, quat=base.yaw_quat(yaw))
