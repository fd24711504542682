"""Every shape of `assets.SHAPES` as a union of convex parts, as static arrays for the ray caster.

A part is a convex polytope {p : n . p <= d for all its planes}, written in the shape's body frame (bottom
centre, z up, metres, before the slot's per-axis `scale`). All parts here are vertical prisms (a convex
polygon extruded over [z0, z1]); the renderer does not rely on that and treats planes generically.

Arrays (built once in numpy at import; index 0 is the shape index of `assets.SHAPES`):
  PLANES       f32  [NUM_SHAPES, MAX_PARTS, MAX_PLANES, 4]  (nx, ny, nz, d), unit normals, pointing out.
               Unused planes are (0, 0, 0, 1), which always holds; unused parts have only those.
  PART_VALID   bool [NUM_SHAPES, MAX_PARTS]   parts first, padding after
  NUM_PARTS    i32  [NUM_SHAPES]
  PART_AABB    f32  [NUM_SHAPES, MAX_PARTS, 2, 3]  (lo, hi) per part (zeros for padding)
  SHAPE_AABB   f32  [NUM_SHAPES, 2, 3]
  BOUND_CENTER f32  [NUM_SHAPES, 3], BOUND_RADIUS f32 [NUM_SHAPES]: a sphere holding the whole shape

Groups: pickable shapes use at most PICKABLE_PARTS parts of PICKABLE_PLANES planes, fixtures at most
FIXTURE_PARTS x FIXTURE_PLANES; slicing PLANES[:, :P, :F] to a group's size loses nothing for its shapes,
which lets the renderer spend per-pixel work only on what a slot can hold.

Letters are laid out in glyph coordinates (gx to the right, gy up) and mapped to the body frame by
x = -gy, y = gx, so that at yaw 0 they read upright in the top view (row = x grows downwards, col = y).
"""
from __future__ import annotations

import numpy as np

from envs.tabletop import assets

_H = assets.PICKABLE_HEIGHT
_W = 0.02          # stroke width of letters and bars: ~2.5 px at the default resolution
_ROUND_SIDES = 10  # n-gon used for round pickables
_RIM_SIDES = 10    # n-gon (and rim boxes) used for round fixtures


# ---------------------------------------------------------------------------------------------------
# Polygon and part builders (numpy, import time only)

def _poly_ccw(poly):
  poly = np.asarray(poly, np.float64)
  area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
  return poly if area > 0 else poly[::-1]


def _prism(poly, z0, z1):
  """Part = convex polygon (xy, any winding) x [z0, z1] -> (planes [n, 4], vertices [2n, 3])."""
  poly = _poly_ccw(poly)
  planes = []
  for a, b in zip(poly, np.roll(poly, -1, axis=0)):
    e = b - a
    n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward for a CCW polygon
    planes.append([n[0], n[1], 0.0, n @ a])
  planes += [[0, 0, 1, z1], [0, 0, -1, -z0]]
  planes = np.array(planes, np.float64)
  verts = np.concatenate([np.c_[poly, np.full(len(poly), z0)], np.c_[poly, np.full(len(poly), z1)]])
  # Convexity check: every vertex satisfies every plane.
  assert np.all(verts @ planes[:, :3].T <= planes[:, 3] + 1e-9), 'part is not convex'
  return planes, verts


def _rect(cx, cy, hx, hy, angle=0.0):
  c, s = np.cos(angle), np.sin(angle)
  corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
  return corners @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _ngon(n, radius, cx=0.0, cy=0.0, phase=0.0):
  a = phase + 2 * np.pi * np.arange(n) / n
  return np.c_[cx + radius * np.cos(a), cy + radius * np.sin(a)]


def _glyph(poly):
  """Glyph (gx right, gy up) -> body frame (x = -gy, y = gx)."""
  poly = np.asarray(poly, np.float64)
  return np.c_[-poly[:, 1], poly[:, 0]]


def _gbox(gx0, gx1, gy0, gy1):
  return _glyph([[gx0, gy0], [gx1, gy0], [gx1, gy1], [gx0, gy1]])


def _gseg(p0, p1, width=_W):
  """A bar of `width` from glyph point p0 to p1 (square ends)."""
  p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
  d = (p1 - p0) / np.linalg.norm(p1 - p0)
  n = np.array([-d[1], d[0]]) * width / 2
  return _glyph([p0 - n, p1 - n, p1 + n, p0 + n])


def _ring_boxes(n, r_out, width, z0, z1):
  """n boxes around a circle whose outer corners meet: an n-gon ring."""
  half_len = r_out * np.tan(np.pi / n)
  rm = r_out - width / 2
  return [_rect(rm * np.cos(a), rm * np.sin(a), width / 2, half_len, a)
          for a in 2 * np.pi * np.arange(n) / n]


# ---------------------------------------------------------------------------------------------------
# The shapes. Each returns a list of (polygon, z0, z1).

def _pickable(polys, height=_H):
  return [(p, 0.0, height) for p in polys]


def _block():
  return _pickable([_rect(0, 0, 0.045, 0.045)])


def _l_block():
  return _pickable([_gbox(-0.045, -0.045 + _W + 0.005, -0.045, 0.045),
                    _gbox(-0.045, 0.035, -0.045, -0.045 + _W + 0.005)])


def _cross():
  a = 0.016
  return _pickable([_rect(0, 0, 0.048, a), _rect(0, 0, a, 0.048)])


def _triangle():
  return _pickable([_ngon(3, 0.05, phase=np.pi)])


def _ring():
  return _pickable(_ring_boxes(8, 0.05, 0.019, 0, 0))


def _pentagon():
  return _pickable([_ngon(5, 0.05, phase=np.pi)])


def _flower():
  parts = [_ngon(6, 0.022)]
  for a in 2 * np.pi * np.arange(5) / 5 + np.pi:
    # An elongated hexagon petal, from near the centre out to the footprint's edge.
    r0, r1, hw = 0.008, 0.05, 0.0135
    local = np.array([[r0, 0], [r0 + 0.012, -hw], [r1 - 0.01, -hw], [r1, 0],
                      [r1 - 0.01, hw], [r0 + 0.012, hw]])
    c, s = np.cos(a), np.sin(a)
    parts.append(local @ np.array([[c, s], [-s, c]]))
  return _pickable(parts)


def _heart():
  lobe_r, lobe_x, lobe_y = 0.025, 0.023, 0.018
  return _pickable([_glyph(_ngon(8, lobe_r, -lobe_x, lobe_y, np.pi / 8)),
                    _glyph(_ngon(8, lobe_r, lobe_x, lobe_y, np.pi / 8)),
                    _glyph([[-0.046, 0.010], [0.046, 0.010], [0.0, -0.048]])])


def _letter_t():
  return _pickable([_gbox(-0.045, 0.045, 0.045 - _W, 0.045), _gbox(-_W / 2, _W / 2, -0.045, 0.045)])


def _letter_v():
  return _pickable([_gseg([-0.036, 0.045], [0.0, -0.045]), _gseg([0.036, 0.045], [0.0, -0.045])])


def _letter_e():
  x0 = -0.035
  return _pickable([_gbox(x0, x0 + _W, -0.045, 0.045),
                    _gbox(x0, 0.038, 0.045 - _W, 0.045),
                    _gbox(x0, 0.028, -_W / 2, _W / 2),
                    _gbox(x0, 0.038, -0.045, -0.045 + _W)])


def _letter_a():
  return _pickable([_gseg([-0.038, -0.046], [-0.004, 0.045]), _gseg([0.038, -0.046], [0.004, 0.045]),
                    _gbox(-0.024, 0.024, -0.018, -0.018 + _W)])


def _letter_m():
  return _pickable([_gbox(-0.045, -0.045 + _W, -0.045, 0.045), _gbox(0.045 - _W, 0.045, -0.045, 0.045),
                    _gseg([-0.035, 0.04], [0.0, -0.01]), _gseg([0.035, 0.04], [0.0, -0.01])])


def _letter_r():
  x0 = -0.036
  return _pickable([_gbox(x0, x0 + _W, -0.045, 0.045),
                    _gbox(x0, 0.03, 0.045 - _W, 0.045),
                    _gbox(0.03 - _W, 0.03, -0.004, 0.045),
                    _gbox(x0, 0.03, -0.004, -0.004 + _W),
                    _gseg([-0.004, 0.0], [0.032, -0.04])])


def _diamond():
  return _pickable([[[-0.05, 0], [0, -0.03], [0.05, 0], [0, 0.03]]])


def _hexagon():
  return _pickable([_ngon(6, 0.05)])


def _round():
  return _pickable([_ngon(_ROUND_SIDES, 0.04)])


def _star():
  r_out, r_in = 0.05, 0.02
  parts = []
  for a in 2 * np.pi * np.arange(5) / 5 + np.pi:
    da = np.pi / 5
    parts.append([[0, 0], [r_in * np.cos(a - da), r_in * np.sin(a - da)], [r_out * np.cos(a), r_out * np.sin(a)],
                  [r_in * np.cos(a + da), r_in * np.sin(a + da)]])
  return _pickable(parts)


def _small_block():
  h = assets.SMALL_BLOCK_SIDE
  return [(_rect(0, 0, h / 2, h / 2), 0.0, h)]


_FLOOR = 0.002  # fixtures' floors: thin, so objects "inside" rest on the table and stay visible


def _bowl():
  d = assets.FIXTURE_DIMS['bowl']
  rim = _ring_boxes(_RIM_SIDES, d['radius'], d['rim_width'], 0, 0)
  return ([(p, 0.0, d['rim_height']) for p in rim]
          + [(_ngon(_RIM_SIDES, d['radius'] - d['rim_width'] / 2, phase=np.pi / _RIM_SIDES), 0.0, _FLOOR)])


def _pan():
  d = assets.FIXTURE_DIMS['pan']
  rim = _ring_boxes(_RIM_SIDES, d['radius'], d['rim_width'], 0, 0)
  handle = _rect(d['radius'] + d['handle_length'] / 2 - 0.005, 0, d['handle_length'] / 2 + 0.005,
                 d['handle_width'] / 2)
  return ([(p, 0.0, d['rim_height']) for p in rim]
          + [(_ngon(_RIM_SIDES, d['radius'] - d['rim_width'] / 2, phase=np.pi / _RIM_SIDES), 0.0, _FLOOR),
             (handle, 0.0, d['rim_height'])])


def _walls(half_x, half_y, w, sides=('-x', '+x', '-y', '+y')):
  out = {'-x': _rect(-half_x + w / 2, 0, w / 2, half_y), '+x': _rect(half_x - w / 2, 0, w / 2, half_y),
         '-y': _rect(0, -half_y + w / 2, half_x, w / 2), '+y': _rect(0, half_y - w / 2, half_x, w / 2)}
  return [out[s] for s in sides]


def _container():
  d = assets.FIXTURE_DIMS['container']
  return ([(p, 0.0, d['wall_height']) for p in _walls(d['half'], d['half'], d['wall_width'])]
          + [(_rect(0, 0, d['half'], d['half']), 0.0, _FLOOR)])


def _frame():
  d = assets.FIXTURE_DIMS['frame']
  return [(p, 0.0, d['height']) for p in _walls(d['half'], d['half'], d['border'])]


def _square():
  d = assets.FIXTURE_DIMS['square']
  return [(_rect(0, 0, d['half'], d['half']), 0.0, d['height'])]


def _pallet():
  d = assets.FIXTURE_DIMS['pallet']
  n, half, h = d['slats'], d['half'], d['height']
  pitch = 2 * half / n
  slats = [(_rect(-half + pitch * (i + 0.5), 0, pitch * 0.32, half), 0.45 * h, h) for i in range(n)]
  runners = [(_rect(0, y, half, 0.018), 0.0, 0.45 * h) for y in (-0.75 * half, 0.0, 0.75 * half)]
  return slats + runners


def _three_sided_rectangle():
  d = assets.FIXTURE_DIMS['three_sided_rectangle']
  walls = _walls(d['depth'] / 2, d['width'] / 2, d['wall_width'], sides=('-x', '-y', '+y'))
  return [(p, 0.0, d['height']) for p in walls]


def _line():
  d = assets.FIXTURE_DIMS['line']
  return [(_rect(0, 0, d['width'] / 2, d['length'] / 2), 0.0, d['height'])]


_BUILDERS = {
    'block': _block, 'l_block': _l_block, 'cross': _cross, 'triangle': _triangle, 'ring': _ring,
    'pentagon': _pentagon, 'flower': _flower, 'heart': _heart, 'letter_t': _letter_t,
    'letter_v': _letter_v, 'letter_e': _letter_e, 'letter_a': _letter_a, 'letter_m': _letter_m,
    'letter_r': _letter_r, 'diamond': _diamond, 'hexagon': _hexagon, 'round': _round, 'star': _star,
    'bowl': _bowl, 'container': _container, 'frame': _frame, 'square': _square, 'pan': _pan,
    'pallet': _pallet, 'three_sided_rectangle': _three_sided_rectangle, 'line': _line,
    'small_block': _small_block,
}


def _ring_fix(parts, height=_H):
  """_ring_boxes parts were built with z = (0, 0); give them the pickable height."""
  return [(p, z0, z1 if z1 > z0 else height) for p, z0, z1 in parts]


def shape_parts(name: str):
  """[(planes [n, 4], vertices [m, 3])] of one shape, in its body frame (numpy float64)."""
  parts = _ring_fix(_BUILDERS[name]())
  return [_prism(p, z0, z1) for p, z0, z1 in parts]


def _build():
  per_shape = [shape_parts(s.name) for s in assets.SHAPES]
  max_parts = max(len(p) for p in per_shape)
  max_planes = max(len(pl) for parts in per_shape for pl, _ in parts)
  ns = len(per_shape)
  planes = np.zeros((ns, max_parts, max_planes, 4), np.float32)
  planes[..., 3] = 1.0
  valid = np.zeros((ns, max_parts), bool)
  part_aabb = np.zeros((ns, max_parts, 2, 3), np.float32)
  shape_aabb = np.zeros((ns, 2, 3), np.float32)
  center = np.zeros((ns, 3), np.float32)
  radius = np.zeros((ns,), np.float32)
  part_planes = np.zeros((ns, max_parts), np.int32)
  for s, parts in enumerate(per_shape):
    allv = []
    for p, (pl, v) in enumerate(parts):
      planes[s, p, :len(pl)] = pl
      part_planes[s, p] = len(pl)
      valid[s, p] = True
      part_aabb[s, p] = v.min(0), v.max(0)
      allv.append(v)
    allv = np.concatenate(allv)
    shape_aabb[s] = allv.min(0), allv.max(0)
    center[s] = 0.5 * (allv.min(0) + allv.max(0))
    radius[s] = np.linalg.norm(allv - center[s], axis=1).max()
  return planes, valid, part_planes, part_aabb, shape_aabb, center, radius


(PLANES, PART_VALID, NUM_PLANES, PART_AABB, SHAPE_AABB, BOUND_CENTER, BOUND_RADIUS) = _build()
NUM_PARTS = PART_VALID.sum(1).astype(np.int32)
MAX_PARTS, MAX_PLANES = PLANES.shape[1], PLANES.shape[2]

PICKABLE_SHAPES = tuple(i for i, s in enumerate(assets.SHAPES) if s.kind == 'pickable')
FIXTURE_SHAPES = tuple(i for i, s in enumerate(assets.SHAPES) if s.kind == 'fixture')
PICKABLE_PARTS = int(NUM_PARTS[list(PICKABLE_SHAPES)].max())
PICKABLE_PLANES = int(NUM_PLANES[list(PICKABLE_SHAPES)].max())
FIXTURE_PARTS = int(NUM_PARTS[list(FIXTURE_SHAPES)].max())
FIXTURE_PLANES = int(NUM_PLANES[list(FIXTURE_SHAPES)].max())
PICKABLE_RADIUS = float(BOUND_RADIUS[list(PICKABLE_SHAPES)].max())
FIXTURE_RADIUS = float(BOUND_RADIUS[list(FIXTURE_SHAPES)].max())


def _check_sizes():
  for i in PICKABLE_SHAPES:
    lo, hi = SHAPE_AABB[i]
    name = assets.SHAPES[i].name
    assert np.all(np.abs(lo[:2]) <= assets.PICKABLE_HALF + 1e-6), name
    assert np.all(np.abs(hi[:2]) <= assets.PICKABLE_HALF + 1e-6), name
    assert lo[2] >= 0 and hi[2] <= assets.PICKABLE_HEIGHT + 1e-6, name


_check_sizes()
