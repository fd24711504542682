"""On-device ray caster for the tabletop scenes: RGB and object-id images, and single-object crops.

Pure JAX, unbatched (vmap outside), jittable; the same code runs on CPU and GPU.

Views (cfg.views, each cfg.height x cfg.width):
  'top'    orthographic, looking down -z, covering exactly the workspace: pixel (r, c) has its centre at
           x = 0.25 + (r + 0.5) * 0.5 / H, y = -0.5 + (c + 0.5) * 1.0 / W (docs/architecture.md).
  'front'  perspective pinhole camera opposite the robot: it looks at the workspace centre (0.5, 0, 0)
           from FRONT_DISTANCE = 1.0 m away along the direction (+cos 45deg, 0, +sin 45deg), i.e. the eye
           is at (1.207, 0, 0.707), tilted 45 degrees down, no roll. Image right = world +y, image up =
           (-sin 45, 0, cos 45). Square pixels with focal length f = min((W/2) / 0.64, (H/2) / 0.27) px
           (64 x 128: f = 100 px, horizontal fov 65.2 deg, vertical fov 35.5 deg): the whole workspace
           is in view (its near corners at x = 0.75 sit at |tan| = 0.61 < 0.64); beyond the table
           (x in [0.15, 0.85], y in [-0.6, 0.6], z = 0) the background colour shows.
  Both views keep image columns along world +y, and row 0 on the robot's side (x = 0.25 first).

Pixel coordinates: `xy_to_top_pixel` and `project` return float (row, col) with pixel centres at integer
values, so `round()` gives the pixel index a point falls in.

How it is fast: every shape is a few convex parts (geometry.py). A camera ray is affine in the pixel
index, and so is each plane's ray parameter (orthographic: t = num / den with den constant per plane;
perspective: 1/t is affine because the ray origin is fixed), so the per-pixel, per-plane work is two
multiply-adds and a max / min. Each slot is cast only inside a fixed-size pixel window around its
projected bounding sphere (sized for the group's largest shape at MAX_SCALE), then the windows are
pasted into the full image and the nearest hit wins. Slots 0..Kp-1 use the pickable group's sizes,
Kp..K-1 the fixtures' (Kp from config.FAMILY_SLOTS, or `num_pickable`). Geometry beyond a window
(an object scaled more than MAX_SCALE, or nearer the front camera than the workspace) is clipped.

Shading: ambient + Lambert from the hit plane's normal and a fixed directional light. Textures are
evaluated at the hit point in the object's scaled body frame, so patterns turn with the object.
"""
from __future__ import annotations

import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets, config, geometry
from envs.tabletop.tasks.base import Scene

# --- fixed rendering constants ---------------------------------------------------------------------
TOP_CAMERA_Z = 2.0           # orthographic rays start this high (above everything)
FRONT_TARGET = (0.5, 0.0, 0.0)
FRONT_DISTANCE = 1.0
FRONT_ELEVATION = math.radians(45.0)
FRONT_TAN_X = 0.64           # half-width of the front view, as tan of the half-angle
FRONT_TAN_Y = 0.27           # least half-height (tan) the front view keeps, for wide aspect ratios
TABLE_X = (0.15, 0.85)
TABLE_Y = (-0.6, 0.6)
TABLE_RGB = (168, 150, 128)         # warm grey: far from every texture colour
BACKGROUND_RGB = (78, 88, 104)      # slate, beyond the table in the front view
LIGHT_DIR = np.array([0.5, 0.3, 1.0]) / np.linalg.norm([0.5, 0.3, 1.0])
AMBIENT = 0.45
PATTERN_PERIOD = 0.032       # metres: 4 px at the default 0.78 cm/px
MAX_SCALE = {'pickable': 1.2, 'fixture': 1.2}  # largest per-axis scale a window is sized for
CROP_MARGIN = 1.15           # crops show the object's bounds times this

_BIG = 1e30
_EPS = 1e-12

_PLANES = geometry.PLANES
_PART_VALID = geometry.PART_VALID
_PATTERN_ID = np.array([assets.PATTERNS.index(t.pattern) for t in assets.TEXTURES], np.int32)
_COLOR_A = np.array([t.color_a for t in assets.TEXTURES], np.float32)
_COLOR_B = np.array([t.color_b for t in assets.TEXTURES], np.float32)


class Camera(NamedTuple):
  """Rays affine in the pixel index (i = row, j = col).

  ortho: origin = b0 + bi * i + bj * j, direction = c.   persp: origin = c, direction = b0 + bi * i + bj * j.
  """
  b0: jax.Array
  bi: jax.Array
  bj: jax.Array
  c: jax.Array


# --- cameras and pixel mappings --------------------------------------------------------------------

def _hw(cfg):
  return int(cfg.height), int(cfg.width)


def _top_camera(h, w) -> Camera:
  mr, mc = 0.5 / h, 1.0 / w
  x0, y0 = assets.WORKSPACE_X[0], assets.WORKSPACE_Y[0]
  return Camera(jnp.array([x0 + 0.5 * mr, y0 + 0.5 * mc, TOP_CAMERA_Z]), jnp.array([mr, 0.0, 0.0]),
                jnp.array([0.0, mc, 0.0]), jnp.array([0.0, 0.0, -1.0]))


def front_basis():
  """(forward, right, up) unit vectors of the front camera (numpy)."""
  ce, se = math.cos(FRONT_ELEVATION), math.sin(FRONT_ELEVATION)
  fwd = np.array([-ce, 0.0, -se])
  right = np.array([0.0, 1.0, 0.0])
  up = np.array([-se, 0.0, ce])
  return fwd, right, up


def front_focal(h, w) -> float:
  return min((w / 2) / FRONT_TAN_X, (h / 2) / FRONT_TAN_Y)


def front_eye():
  fwd, _, _ = front_basis()
  return np.array(FRONT_TARGET) - FRONT_DISTANCE * fwd


def _persp_camera(eye, h, w) -> Camera:
  fwd, right, up = (jnp.asarray(v, jnp.float32) for v in front_basis())
  f = front_focal(h, w)
  b0 = fwd + ((0.5 - w / 2) * right - (0.5 - h / 2) * up) / f
  return Camera(b0, -up / f, right / f, jnp.asarray(eye, jnp.float32))


def xy_to_top_pixel(xy, cfg):
  """World (x, y) [..., 2] -> float (row, col) [..., 2] in the top view; centres at integers."""
  h, w = _hw(cfg)
  xy = jnp.asarray(xy, jnp.float32)
  r = (xy[..., 0] - assets.WORKSPACE_X[0]) * h / (assets.WORKSPACE_X[1] - assets.WORKSPACE_X[0]) - 0.5
  c = (xy[..., 1] - assets.WORKSPACE_Y[0]) * w / (assets.WORKSPACE_Y[1] - assets.WORKSPACE_Y[0]) - 0.5
  return jnp.stack([r, c], -1)


def top_pixel_to_xy(rc, cfg):
  """(row, col) [..., 2] (ints or floats) -> world (x, y) [..., 2] of that point of the top view."""
  h, w = _hw(cfg)
  rc = jnp.asarray(rc, jnp.float32)
  x = assets.WORKSPACE_X[0] + (rc[..., 0] + 0.5) * (assets.WORKSPACE_X[1] - assets.WORKSPACE_X[0]) / h
  y = assets.WORKSPACE_Y[0] + (rc[..., 1] + 0.5) * (assets.WORKSPACE_Y[1] - assets.WORKSPACE_Y[0]) / w
  return jnp.stack([x, y], -1)


def project(view: str, xyz, cfg):
  """World points [..., 3] -> float (row, col) [..., 2] in `view`; pixel centres at integers."""
  xyz = jnp.asarray(xyz, jnp.float32)
  if view == 'top':
    return xy_to_top_pixel(xyz[..., :2], cfg)
  if view != 'front':
    raise ValueError(f'unknown view {view!r}')
  h, w = _hw(cfg)
  fwd, right, up = (jnp.asarray(v, jnp.float32) for v in front_basis())
  v = xyz - jnp.asarray(front_eye(), jnp.float32)
  depth = v @ fwd
  f = front_focal(h, w)
  col = f * (v @ right) / depth + w / 2 - 0.5
  row = -f * (v @ up) / depth + h / 2 - 0.5
  return jnp.stack([row, col], -1)


def _front_window_radius(h, w, radius):
  """Pixels a sphere of `radius` can cover in the front view, anywhere near the workspace."""
  fwd, _, _ = front_basis()
  eye = front_eye()
  corners = np.array([[x, y, z] for x in (0.25, 0.8) for y in (-0.5, 0.5) for z in (0.0, 0.1)])
  zmin = ((corners - eye) @ fwd).min()
  # 1.25: a sphere off the optical axis projects to an ellipse up to ~1/cos(angle) longer.
  return 1.25 * front_focal(h, w) * radius / (zmin - radius)


def _window(view, kind, h, w):
  radius = (geometry.PICKABLE_RADIUS if kind == 'pickable' else geometry.FIXTURE_RADIUS) * MAX_SCALE[kind]
  if view == 'top':
    rpx = radius * max(h / 0.5, w / 1.0)
  else:
    rpx = _front_window_radius(h, w, radius)
  size = 2 * int(math.ceil(rpx)) + 2
  return min(size, h), min(size, w)


# --- ray casting -----------------------------------------------------------------------------------

def quat_to_rot(q):
  """wxyz quaternion [4] -> rotation matrix [3, 3] (normalises q)."""
  q = q / jnp.maximum(jnp.linalg.norm(q), 1e-12)
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _safe(x):
  """Away from zero, keeping the sign (-0.0 counts as positive), so divisions stay finite."""
  return jnp.where(x < 0, jnp.minimum(x, -_EPS), jnp.maximum(x, _EPS))


def _pattern_mask(pattern, uv):
  """bool [...]: True where a texture shows its second colour, at body-frame points uv [..., 2]."""
  p = PATTERN_PERIOD
  u, v = uv[..., 0], uv[..., 1]
  half = lambda a: (jnp.floor(a / (0.5 * p)).astype(jnp.int32) % 2) == 1
  du, dv = u - p * jnp.round(u / p), v - p * jnp.round(v / p)
  masks = (
      jnp.zeros_like(u, bool),                                   # flat
      half(u),                                                   # stripes
      half(u) ^ half(v),                                         # checkers
      du * du + dv * dv < (0.3 * p) ** 2,                        # dots
      half((u + v) / math.sqrt(2.0)),                            # diagonal
      half(jnp.sqrt(u * u + v * v)),                             # rings
  )
  out = masks[0]
  for idx, m in enumerate(masks[1:], start=1):
    out = jnp.where(pattern == idx, m, out)
  return out


_FACE_SHIFT = 4
_FACE_BITS = (1 << _FACE_SHIFT) - 1
_CODE_BITS = (1 << (2 * _FACE_SHIFT)) - 1
assert max(geometry.MAX_PARTS, geometry.MAX_PLANES) <= 1 << _FACE_SHIFT


def _with_code(x, code, mask):
  """x with its low mantissa bits replaced by `code` (a relative change below 2^-15)."""
  bits = jax.lax.bitcast_convert_type(x, jnp.int32)
  return jax.lax.bitcast_convert_type((bits & ~mask) | code, jnp.float32)


def _code(x, mask):
  return jax.lax.bitcast_convert_type(x, jnp.int32) & mask


def _slot_window(planes, valid, rot, pos, scale, active, texture, cam: Camera, r0, c0, wh, ww, ortho):
  """One slot cast inside its window: (t f32 [wh, ww] (inf: miss), rgb f32 [wh, ww, 3] shaded)."""
  to_geom = lambda v: (rot.T @ v) / scale       # world vector -> unscaled body frame
  n, d = planes[..., :3], planes[..., 3]        # [P, F, 3], [P, F]
  fold = cam.b0 + cam.bi * r0.astype(jnp.float32) + cam.bj * c0.astype(jnp.float32)
  if ortho:
    o0, oi, oj, dv = to_geom(fold - pos), to_geom(cam.bi), to_geom(cam.bj), to_geom(cam.c)
    den = n @ dv
    coef = jnp.stack([d - n @ o0, -(n @ oi), -(n @ oj)], -1) / _safe(den)[..., None]  # t, affine in (i, j)
    lower = den < 0                               # entering planes bound t from below
  else:
    e, d0, di, dj = to_geom(cam.c - pos), to_geom(fold), to_geom(cam.bi), to_geom(cam.bj)
    num = d - n @ e
    coef = jnp.stack([n @ d0, n @ di, n @ dj], -1) / _safe(num)[..., None]  # s = 1/t, affine in (i, j)
    lower = num >= 0
  lo_c = jnp.where(lower[..., None], coef, jnp.array([-_BIG, 0.0, 0.0]))
  hi_c = jnp.where(lower[..., None], jnp.array([_BIG, 0.0, 0.0]), coef)
  n_world = (n / scale) @ rot.T
  n_world = n_world / jnp.maximum(jnp.linalg.norm(n_world, axis=-1, keepdims=True), 1e-9)
  shade_pf = AMBIENT + (1 - AMBIENT) * jnp.maximum(n_world @ jnp.asarray(LIGHT_DIR, jnp.float32), 0.0)
  num_parts, num_planes = planes.shape[:2]
  pix = jnp.arange(wh * ww)
  ii = (pix // ww).astype(jnp.float32)
  jj = (pix % ww).astype(jnp.float32)
  # Planes unrolled, parts and pixels vectorised [P, N]: one fused chain of max / min. The index of the
  # binding entry plane rides in the 4 low mantissa bits of the bound (and then the part's index in the
  # next 4 bits of t), so no argmax / argmin is needed: those cost XLA's CPU backend 3-4x the chain.
  lo = jnp.full((num_parts, ii.size), -_BIG)
  hi = jnp.full((num_parts, ii.size), _BIG)
  for f in range(num_planes):
    vl = lo_c[:, f, 0:1] + lo_c[:, f, 1:2] * ii + lo_c[:, f, 2:3] * jj
    vh = hi_c[:, f, 0:1] + hi_c[:, f, 1:2] * ii + hi_c[:, f, 2:3] * jj
    if ortho:
      vl = _with_code(vl, f, _FACE_BITS)
    else:
      vh = _with_code(vh, f, _FACE_BITS)
    lo = jnp.maximum(lo, vl)
    hi = jnp.minimum(hi, vh)
  if ortho:
    hit = (lo <= hi) & (lo > 0)
    t, face = lo, _code(lo, _FACE_BITS)
  else:
    hit = (jnp.maximum(lo, 0.0) <= hi) & (hi > 0)
    t, face = 1.0 / jnp.where(hit, hi, 1.0), _code(hi, _FACE_BITS)
  code = (jnp.arange(num_parts, dtype=jnp.int32)[:, None] << _FACE_SHIFT) | face
  t = jnp.where(hit & valid[:, None] & active, _with_code(t, code, _CODE_BITS), jnp.inf)
  t_min = jnp.min(t, 0)                          # [N]
  code = _code(t_min, _CODE_BITS)
  shade = shade_pf.reshape(-1)[(code >> _FACE_SHIFT) * num_planes + (code & _FACE_BITS)]
  # Hit point in the scaled body frame: textures are painted there.
  ts = jnp.where(jnp.isfinite(t_min), t_min, 0.0)[:, None]
  if ortho:
    p_geom = o0 + oi * ii[:, None] + oj * jj[:, None] + ts * dv
  else:
    p_geom = e + ts * (d0 + di * ii[:, None] + dj * jj[:, None])
  local = p_geom * scale
  second = _pattern_mask(jnp.asarray(_PATTERN_ID)[texture], local[:, :2])
  color = jnp.where(second[:, None], jnp.asarray(_COLOR_B)[texture], jnp.asarray(_COLOR_A)[texture])
  rgb = color * shade[:, None]
  return t_min.reshape(wh, ww), rgb.reshape(wh, ww, 3)


class _Slots(NamedTuple):
  pos: jax.Array     # [K, 3]
  rot: jax.Array     # [K, 3, 3]
  scale: jax.Array   # [K, 3]
  shape: jax.Array   # [K]
  texture: jax.Array  # [K]
  active: jax.Array  # [K]


def _slots_of(scene: Scene) -> _Slots:
  sl = _Slots(jnp.asarray(scene.pos, jnp.float32), jax.vmap(quat_to_rot)(jnp.asarray(scene.quat, jnp.float32)),
              jnp.maximum(jnp.asarray(scene.scale, jnp.float32), 1e-3), jnp.asarray(scene.shape, jnp.int32),
              jnp.asarray(scene.texture, jnp.int32), jnp.asarray(scene.active, bool))
  # A scene XLA can prove empty (a task without a goal scene renders all slots inactive) would otherwise
  # have its whole [B, K, parts, pixels] cast constant-folded at compile time, element by element:
  # 64 s of a 140 s compile for same_shape at batch 256. The barrier hides the values from the folder.
  return jax.lax.optimization_barrier(sl)


def _cast_group(sl: _Slots, cam, cam_axis, r0, c0, parts, planes_n, wh, ww, ortho):
  planes = jnp.asarray(_PLANES[:, :parts, :planes_n])[sl.shape]
  valid = jnp.asarray(_PART_VALID[:, :parts])[sl.shape]
  fn = lambda p, v, rot, pos, s, a, tx, cm, r, c: _slot_window(p, v, rot, pos, s, a, tx, cm, r, c, wh, ww, ortho)
  return jax.vmap(fn, in_axes=(0, 0, 0, 0, 0, 0, 0, cam_axis, 0, 0))(
      planes, valid, sl.rot, sl.pos, sl.scale, sl.active, sl.texture, cam, r0, c0)


def _backdrop(cam: Camera, ortho, h, w):
  """Table and background: (t f32 [h, w] (inf off the table), rgb f32 [h, w, 3])."""
  i = jnp.arange(h, dtype=jnp.float32)[:, None, None]
  j = jnp.arange(w, dtype=jnp.float32)[None, :, None]
  affine = cam.b0 + cam.bi * i + cam.bj * j                     # [h, w, 3]
  org, dirn = (affine, jnp.broadcast_to(cam.c, affine.shape)) if ortho else \
      (jnp.broadcast_to(cam.c, affine.shape), affine)
  down = dirn[..., 2] < 0
  t_tab = -org[..., 2] / jnp.where(down, dirn[..., 2], -1.0)
  x_tab = org[..., 0] + t_tab * dirn[..., 0]
  y_tab = org[..., 1] + t_tab * dirn[..., 1]
  on_table = (down & (x_tab >= TABLE_X[0]) & (x_tab <= TABLE_X[1])
              & (y_tab >= TABLE_Y[0]) & (y_tab <= TABLE_Y[1]))
  tab_shade = AMBIENT + (1 - AMBIENT) * float(max(LIGHT_DIR[2], 0.0))
  rgb = jnp.where(on_table[..., None], jnp.asarray(TABLE_RGB, jnp.float32) * tab_shade,
                  jnp.asarray(BACKGROUND_RGB, jnp.float32))
  return jnp.where(on_table, t_tab, jnp.inf), rgb


def _composite(cam: Camera, ortho, windows, h, w):
  """Paste slot windows [(t [wh, ww], rgb [wh, ww, 3], r0, c0, id)] over the backdrop, nearest wins.

  Slot by slot, touching only each window (a dynamic slice), not full-size per-slot images.
  """
  t_buf, rgb_buf = _backdrop(cam, ortho, h, w)
  id_buf = jnp.zeros((h, w), jnp.int32)
  for t_w, rgb_w, r0, c0, slot_id in windows:
    wh, ww = t_w.shape
    t_old = jax.lax.dynamic_slice(t_buf, (r0, c0), (wh, ww))
    rgb_old = jax.lax.dynamic_slice(rgb_buf, (r0, c0, 0), (wh, ww, 3))
    id_old = jax.lax.dynamic_slice(id_buf, (r0, c0), (wh, ww))
    nearer = t_w < t_old
    t_buf = jax.lax.dynamic_update_slice(t_buf, jnp.where(nearer, t_w, t_old), (r0, c0))
    rgb_buf = jax.lax.dynamic_update_slice(rgb_buf, jnp.where(nearer[..., None], rgb_w, rgb_old), (r0, c0, 0))
    id_buf = jax.lax.dynamic_update_slice(id_buf, jnp.where(nearer, slot_id, id_old), (r0, c0))
  rgb = jnp.clip(jnp.round(rgb_buf), 0, 255).astype(jnp.uint8)
  return rgb, id_buf.astype(jnp.uint8)


# --- public API ------------------------------------------------------------------------------------

def _num_pickable(cfg, k, num_pickable):
  if num_pickable is not None:
    return int(num_pickable)
  slots = config.FAMILY_SLOTS[config.family(cfg)]
  return slots['pickable'] if slots['pickable'] + slots['fixture'] == k else k


def _groups(k, kp):
  """[(kind, slice)] of the non-empty slot groups."""
  out = [('pickable', slice(0, kp)), ('fixture', slice(kp, k))]
  return [(kind, s) for kind, s in out if s.stop > s.start]


_GROUP_SIZE = {'pickable': (geometry.PICKABLE_PARTS, geometry.PICKABLE_PLANES),
               'fixture': (geometry.FIXTURE_PARTS, geometry.FIXTURE_PLANES)}


def _view_camera(view, h, w):
  if view == 'top':
    return _top_camera(h, w), True
  return _persp_camera(front_eye(), h, w), False


def _render_view(sl: _Slots, view, cfg, kp):
  h, w = _hw(cfg)
  cam, ortho = _view_camera(view, h, w)
  center = sl.pos + jnp.einsum('kij,kj->ki', sl.rot, sl.scale * jnp.asarray(geometry.BOUND_CENTER)[sl.shape])
  rc = project(view, center, cfg)
  windows = []
  for kind, s in _groups(sl.pos.shape[0], kp):
    wh, ww = _window(view, kind, h, w)
    r0 = jnp.clip(jnp.round(rc[s, 0] - (wh - 1) / 2), 0, h - wh).astype(jnp.int32)
    c0 = jnp.clip(jnp.round(rc[s, 1] - (ww - 1) / 2), 0, w - ww).astype(jnp.int32)
    sub = jax.tree_util.tree_map(lambda a: a[s], sl)
    t_w, rgb_w = _cast_group(sub, cam, None, r0, c0, *_GROUP_SIZE[kind], wh, ww, ortho)
    windows += [(t_w[i], rgb_w[i], r0[i], c0[i], s.start + i + 1) for i in range(s.stop - s.start)]
  return _composite(cam, ortho, windows, h, w)


def render(scene: Scene, cfg, num_pickable: int | None = None):
  """Scene (K slots) -> (rgb u8 [V, H, W, 3], ids u8 [V, H, W]) for the views cfg.views.

  ids: 0 = table / background, k + 1 = slot k. Inactive slots are not drawn. `num_pickable`: slots
  0..num_pickable-1 get pickable-sized windows, the rest fixture-sized; default: the family's split
  when K matches it, else all K.
  """
  k = scene.pos.shape[0]
  sl = _slots_of(scene)
  kp = _num_pickable(cfg, k, num_pickable)
  out = [_render_view(sl, v, cfg, kp) for v in cfg.views]
  return jnp.stack([o[0] for o in out]), jnp.stack([o[1] for o in out])


def _crop_cameras(sl: _Slots, view, h, w, ww):
  """Per-slot zoomed cameras, with the object at (0.5, 0, 0) at yaw 0; object centred in the image."""
  s = sl.scale
  centre = jnp.array(FRONT_TARGET, jnp.float32)
  if view == 'top':
    aabb = jnp.asarray(geometry.SHAPE_AABB)[sl.shape] * s[:, None]           # [K, 2, 3]
    mid = 0.5 * (aabb[:, 0] + aabb[:, 1])
    half = jnp.max(0.5 * (aabb[:, 1, :2] - aabb[:, 0, :2]), -1)
    m = 2 * CROP_MARGIN * jnp.maximum(half, 0.01) / h                           # metres per pixel [K]
    z = jnp.zeros_like(m)
    b0 = jnp.stack([centre[0] + mid[:, 0] - (h / 2 - 0.5) * m, centre[1] + mid[:, 1] - (w / 2 - 0.5) * m,
                    jnp.full_like(m, TOP_CAMERA_Z)], -1)
    cam = Camera(b0, jnp.stack([m, z, z], -1), jnp.stack([z, m, z], -1),
                 jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), b0.shape))
    return cam, True
  fwd, _, _ = front_basis()
  target = centre + s * jnp.asarray(geometry.BOUND_CENTER)[sl.shape]
  radius = jnp.asarray(geometry.BOUND_RADIUS)[sl.shape] * jnp.max(s, -1)
  half_v = math.atan((h / 2) / front_focal(h, w))
  dist = CROP_MARGIN * radius / math.sin(half_v)
  eyes = target - dist[:, None] * jnp.asarray(fwd, jnp.float32)
  base = _persp_camera(np.zeros(3), h, w)
  kk = eyes.shape[0]
  tile = lambda v: jnp.broadcast_to(v, (kk, 3))
  return Camera(tile(base.b0), tile(base.bi), tile(base.bj), eyes), False


def render_crops(scene: Scene, cfg, num_pickable: int | None = None):
  """u8 [K, V, H, W, 3]: each slot alone on the table, centred, at yaw 0, in a camera zoomed to its size.

  Used as prompt images ("single-object crops"). Inactive slots are black.
  """
  h, w = _hw(cfg)
  k = scene.pos.shape[0]
  sl = _slots_of(scene)
  sl = sl._replace(pos=jnp.broadcast_to(jnp.array(FRONT_TARGET, jnp.float32), sl.pos.shape),
                   rot=jnp.broadcast_to(jnp.eye(3), sl.rot.shape))
  kp = _num_pickable(cfg, k, num_pickable)
  views = []
  for view in cfg.views:
    # The object fits an h x h square of the image (front: the sphere, plus perspective slack).
    ww = min(w, h if view == 'top' else h + h // 4)
    c0_static = (w - ww) // 2
    cams, ortho = _crop_cameras(sl, view, h, w, ww)
    imgs = []
    for kind, s in _groups(k, kp):
      sub = jax.tree_util.tree_map(lambda a: a[s], sl)
      cam = jax.tree_util.tree_map(lambda a: a[s], cams)
      n = s.stop - s.start
      r0 = jnp.zeros((n,), jnp.int32)
      c0 = jnp.full((n,), c0_static, jnp.int32)
      t_w, rgb_w = _cast_group(sub, cam, 0, r0, c0, *_GROUP_SIZE[kind], h, ww, ortho)
      one = lambda t1, c1, cm: _composite(cm, ortho, [(t1, c1, 0, c0_static, 1)], h, w)[0]
      imgs.append(jax.vmap(one)(t_w, rgb_w, cam))
    img = jnp.concatenate(imgs)
    views.append(jnp.where(sl.active[:, None, None, None], img, jnp.uint8(0)))
  return jnp.stack(views, 1)


# --- looking at it ---------------------------------------------------------------------------------

def write_png(path: str, img) -> None:
  """Minimal PNG writer (8-bit RGB or grey) with numpy + zlib: no image library needed. Missing parent
  folders are made, since every caller names a figure by the path it should land at."""
  import struct
  import zlib
  img = np.asarray(img, np.uint8)
  if img.ndim == 2:
    img = img[..., None]
  h, w, c = img.shape
  color_type = {1: 0, 3: 2}[c]
  raw = b''.join(b'\x00' + img[r].tobytes() for r in range(h))
  chunk = lambda tag, data: (struct.pack('>I', len(data)) + tag + data
                             + struct.pack('>I', zlib.crc32(tag + data) & 0xffffffff))
  png = (b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack('>IIBBBBB', w, h, 8, color_type, 0, 0, 0))
         + chunk(b'IDAT', zlib.compress(raw, 6)) + chunk(b'IEND', b''))
  if os.path.dirname(path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, 'wb') as f:
    f.write(png)


def _upscale(img, k):
  return np.kron(np.asarray(img), np.ones((k, k, 1), np.uint8))


def save_montages(out_dir: str = 'docs/img', textures=('white', 'red_stripes', 'green_checkers',
                                                        'yellow_dots', 'cyan_diagonal', 'olive_rings')):
  """Writes shapes_top.png / shapes_front.png (every shape x a few textures, as crops) and
  scene_top.png / scene_front.png (a sample scene with bases and objects, default resolution x4)."""
  from envs.tabletop.tasks.base import yaw_quat
  os.makedirs(out_dir, exist_ok=True)
  cfg = config.env_config('same_shape')
  cfg.height, cfg.width = 64, 64
  order = list(geometry.PICKABLE_SHAPES) + list(geometry.FIXTURE_SHAPES)
  k = len(order)
  rows = {'top': [], 'front': []}
  for tex in textures:
    scene = Scene(pos=jnp.zeros((k, 3)), quat=jnp.tile(jnp.array([1.0, 0, 0, 0]), (k, 1)),
                  shape=jnp.array(order), texture=jnp.full((k,), assets.TEXTURE_INDEX[tex]),
                  scale=jnp.ones((k, 3)), active=jnp.ones((k,), bool))
    crops = np.asarray(jax.jit(lambda s: render_crops(s, cfg, len(geometry.PICKABLE_SHAPES)))(scene))
    for v, view in enumerate(cfg.views):
      rows[view].append(np.concatenate([np.pad(c[v], ((1, 1), (1, 1), (0, 0))) for c in crops], 1))
  for view in rows:
    write_png(os.path.join(out_dir, f'shapes_{view}.png'), _upscale(np.concatenate(rows[view], 0), 2))
  # A sample reasoning-family scene: 6 pickables and 6 bases at default resolution.
  cfg = config.env_config('same_shape')
  pick = [assets.SHAPE_INDEX[n] for n in ('block', 'letter_a', 'star', 'heart', 'l_block', 'flower')]
  fix = [assets.SHAPE_INDEX[n] for n in ('bowl', 'container', 'frame', 'pan', 'pallet', 'square')]
  pos = np.array([[0.32, -0.42], [0.45, -0.38], [0.68, -0.4], [0.33, 0.42], [0.7, 0.0], [0.55, 0.43],
                  [0.38, -0.2], [0.62, -0.2], [0.38, 0.05], [0.62, 0.12], [0.38, 0.28], [0.64, 0.33]])
  pos = np.c_[pos, np.zeros(12)]
  pos[6, :2] = (0.39, -0.19)
  scene = Scene(pos=jnp.asarray(pos, jnp.float32), quat=yaw_quat(jnp.linspace(0.0, 2.5, 12)),
                shape=jnp.array(pick + fix), texture=jnp.arange(12) + 6,
                scale=jnp.concatenate([jnp.ones((6, 3)), jnp.full((6, 3), 0.8)]), active=jnp.ones((12,), bool))
  rgb, _ = jax.jit(lambda s: render(s, cfg))(scene)
  for v, view in enumerate(cfg.views):
    write_png(os.path.join(out_dir, f'scene_{view}.png'), _upscale(rgb[v], 4))
