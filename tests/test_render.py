"""Renderer: exact top-view mapping, front-view projection, ids, determinism, vmap, and whether shapes and
textures can be told apart at the default resolution."""
import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets, config, geometry, render
from envs.tabletop.tasks.base import Scene, yaw_quat


def _cfg(task='rearrange', views=('top', 'front')):
  c = config.env_config(task)
  c.views = views
  return c


@functools.lru_cache(maxsize=None)
def _renderer(task, views, batched):
  cfg = _cfg(task, views)
  f = lambda s: render.render(s, cfg)
  return jax.jit(jax.vmap(f) if batched else f)


def _scene(pos, yaw, shape, texture, active, scale=None):
  k = len(shape)
  return Scene(pos=jnp.asarray(pos, jnp.float32), quat=yaw_quat(jnp.asarray(yaw, jnp.float32)),
               shape=jnp.asarray(shape, jnp.int32), texture=jnp.asarray(texture, jnp.int32),
               scale=jnp.ones((k, 3)) if scale is None else jnp.asarray(scale, jnp.float32),
               active=jnp.asarray(active, bool))


def _one_block_scene(x, y, slot=1):
  pos = np.array([[0.3, -0.4, 0.0], [0.3, 0.4, 0.0], [0.7, -0.4, 0.0], [0.7, 0.4, 0.0]])
  pos[slot] = (x, y, 0.0)
  active = np.zeros(4, bool)
  active[slot] = True
  return _scene(pos, np.zeros(4), [assets.SHAPE_INDEX['block']] * 4, [0, 1, 2, 3], active)


def test_pixel_mapping_roundtrip():
  cfg = _cfg()
  rc = jnp.array([[0, 0], [63, 127], [10, 77]])
  np.testing.assert_allclose(render.xy_to_top_pixel(render.top_pixel_to_xy(rc, cfg), cfg), rc, atol=1e-4)
  np.testing.assert_allclose(render.top_pixel_to_xy(jnp.array([0, 0]), cfg), [0.25 + 0.25 / 64, -0.5 + 0.5 / 128])
  # The workspace centre is the front camera's optical axis: the image centre.
  np.testing.assert_allclose(render.project('front', jnp.array([0.5, 0.0, 0.0]), cfg), [31.5, 63.5], atol=1e-3)


def test_known_pose_both_views_and_inactive_slots():
  cfg = _cfg()
  x, y = render.top_pixel_to_xy(jnp.array([30, 70]), cfg)
  rgb, ids = _renderer('rearrange', cfg.views, False)(_one_block_scene(float(x), float(y)))
  assert rgb.shape == (2, 64, 128, 3) and rgb.dtype == jnp.uint8 and ids.shape == (2, 64, 128)
  ids = np.asarray(ids)
  assert set(np.unique(ids)) == {0, 2}, 'only the active slot (id 1 + 1) may appear'
  # Top: the block (0.09 m square) covers exactly the pixels whose centres fall inside it.
  top = ids[0] == 2
  rows, cols = np.nonzero(top)
  half = 0.045
  cx = 0.25 + (np.arange(64) + 0.5) * 0.5 / 64
  cy = -0.5 + (np.arange(128) + 0.5) / 128
  expect = (np.abs(cx - x)[:, None] < half) & (np.abs(cy - y)[None, :] < half)
  np.testing.assert_array_equal(top, expect)
  assert ids[0, 30, 70] == 2
  # Front: the block's top centre projects onto its own pixels; far away there is none of it.
  r, c = np.round(np.asarray(render.project('front', jnp.array([x, y, 0.04]), cfg))).astype(int)
  assert ids[1, r, c] == 2
  rr, cc = np.nonzero(ids[1] == 2)
  assert abs(rr.mean() - r) < 3 and abs(cc.mean() - c) < 3 and 40 < rr.size < 400
  # The table is drawn in the top view everywhere else, and the front view shows background beyond it.
  rgb = np.asarray(rgb)
  assert np.all(rgb[0][~top] == rgb[0, 0, 0])
  assert not np.array_equal(rgb[1, 0, 0], rgb[1, 63, 64])


def test_moving_an_object_moves_its_pixels_exactly():
  cfg = _cfg()
  f = _renderer('rearrange', cfg.views, False)
  x0, y0 = render.top_pixel_to_xy(jnp.array([20, 40]), cfg)
  x1, y1 = render.top_pixel_to_xy(jnp.array([27, 95]), cfg)
  a = np.asarray(f(_one_block_scene(float(x0), float(y0)))[1][0])
  b = np.asarray(f(_one_block_scene(float(x1), float(y1)))[1][0])
  np.testing.assert_array_equal(np.roll(a, (7, 55), (0, 1)), b)


def _random_scenes(key, n, k=4):
  k1, k2, k3, k4, k5 = jax.random.split(key, 5)
  xy = jax.random.uniform(k1, (n, k, 2), minval=jnp.array([0.3, -0.45]), maxval=jnp.array([0.7, 0.45]))
  pos = jnp.concatenate([xy, jnp.zeros((n, k, 1))], -1)
  return Scene(pos=pos, quat=yaw_quat(jax.random.uniform(k2, (n, k), maxval=6.3)),
               shape=jax.random.choice(k3, jnp.array(assets.PICKABLE_TRAIN), (n, k)),
               texture=jax.random.randint(k4, (n, k), 0, assets.NUM_TEXTURES),
               scale=jax.random.uniform(k5, (n, k, 3), minval=0.8, maxval=1.2),
               active=jnp.array([[True, True, False, True]] * n))


def test_deterministic_and_batch_equals_single():
  cfg = _cfg()
  scenes = _random_scenes(jax.random.PRNGKey(3), 3)
  rgb_b, ids_b = _renderer('rearrange', cfg.views, True)(scenes)
  rgb_b2, ids_b2 = _renderer('rearrange', cfg.views, True)(scenes)
  np.testing.assert_array_equal(rgb_b, rgb_b2)
  np.testing.assert_array_equal(ids_b, ids_b2)
  single = _renderer('rearrange', cfg.views, False)
  for i in range(3):
    rgb, ids = single(jax.tree_util.tree_map(lambda a: a[i], scenes))
    np.testing.assert_array_equal(rgb, rgb_b[i])
    np.testing.assert_array_equal(ids, ids_b[i])
    assert 3 not in np.asarray(ids) and set(np.unique(ids)) <= {0, 1, 2, 4}


def test_crops_centred_and_inactive_black():
  cfg = _cfg()
  scene = _random_scenes(jax.random.PRNGKey(5), 1)
  scene = jax.tree_util.tree_map(lambda a: a[0], scene)
  crops = np.asarray(jax.jit(lambda s: render.render_crops(s, cfg))(scene))
  assert crops.shape == (4, 2, 64, 128, 3) and crops.dtype == np.uint8
  assert np.all(crops[2] == 0)
  table = np.asarray(render.TABLE_RGB) * (render.AMBIENT + (1 - render.AMBIENT) * render.LIGHT_DIR[2])
  for k in (0, 1, 3):
    for v in range(2):
      img = crops[k, v].astype(float)
      obj = np.abs(img - np.round(table)).sum(-1) > 3
      obj &= np.abs(img - np.asarray(render.BACKGROUND_RGB)).sum(-1) > 3
      rr, cc = np.nonzero(obj)
      assert rr.size > 0.1 * 64 * 64, (k, v)           # zoomed: the object fills much of the crop
      assert abs(rr.mean() - 31.5) < 8 and abs(cc.mean() - 63.5) < 8, (k, v)


# --- can a small classifier tell shapes and textures apart? -------------------------------------------

_WIN = 20


def _windows(shapes, textures, key):
  """Single objects at random yaw / position in the default top view -> 20x20 windows around them."""
  n = shapes.shape[0]
  k1, k2 = jax.random.split(key)
  xy = jax.random.uniform(k1, (n, 1, 2), minval=jnp.array([0.32, -0.4]), maxval=jnp.array([0.68, 0.4]))
  scenes = Scene(pos=jnp.concatenate([xy, jnp.zeros((n, 1, 1))], -1),
                 quat=yaw_quat(jax.random.uniform(k2, (n, 1), maxval=2 * np.pi)),
                 shape=shapes[:, None], texture=textures[:, None], scale=jnp.ones((n, 1, 3)),
                 active=jnp.ones((n, 1), bool))
  rgb, _ = _renderer('rearrange', ('top',), True)(scenes)
  cfg = _cfg()
  rc = np.round(np.asarray(render.xy_to_top_pixel(xy[:, 0], cfg))).astype(int)
  img = np.pad(np.asarray(rgb[:, 0]), ((0, 0), (_WIN, _WIN), (_WIN, _WIN), (0, 0)))
  out = np.stack([img[i, r + _WIN // 2:r + _WIN // 2 + _WIN, c + _WIN // 2:c + _WIN // 2 + _WIN]
                  for i, (r, c) in enumerate(rc)])
  return out.astype(np.float32) / 255.0


def _train_classifier(x, y, num_classes, steps=800, seed=0):
  """Tiny conv net (2 conv + dense), Adam by hand, full-batch-ish SGD; returns a predict fn."""
  key = jax.random.PRNGKey(seed)
  ks = jax.random.split(key, 4)
  params = {
      'c1': jax.random.normal(ks[0], (3, 3, 3, 32)) * 0.3, 'b1': jnp.zeros(32),
      'c2': jax.random.normal(ks[1], (3, 3, 32, 64)) * 0.06, 'b2': jnp.zeros(64),
      'w': jax.random.normal(ks[2], (5 * 5 * 64, num_classes)) * 0.02, 'b': jnp.zeros(num_classes)}

  def net(p, xb):
    dn = ('NHWC', 'HWIO', 'NHWC')
    h = jax.nn.relu(jax.lax.conv_general_dilated(xb, p['c1'], (2, 2), 'SAME', dimension_numbers=dn) + p['b1'])
    h = jax.nn.relu(jax.lax.conv_general_dilated(h, p['c2'], (2, 2), 'SAME', dimension_numbers=dn) + p['b2'])
    return h.reshape(h.shape[0], -1) @ p['w'] + p['b']

  def loss(p, xb, yb):
    return -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(net(p, xb)), yb[:, None], 1))

  @jax.jit
  def step(p, m, v, i, xb, yb):
    g = jax.grad(loss)(p, xb, yb)
    m = jax.tree_util.tree_map(lambda a, b: 0.9 * a + 0.1 * b, m, g)
    v = jax.tree_util.tree_map(lambda a, b: 0.999 * a + 0.001 * b * b, v, g)
    lr = 3e-3
    p = jax.tree_util.tree_map(lambda a, mm, vv: a - lr * (mm / (1 - 0.9 ** i)) / (jnp.sqrt(vv / (1 - 0.999 ** i)) + 1e-8),
                               p, m, v)
    return p, m, v

  m = jax.tree_util.tree_map(jnp.zeros_like, params)
  v = jax.tree_util.tree_map(jnp.zeros_like, params)
  rng = np.random.default_rng(seed)
  for i in range(1, steps + 1):
    idx = rng.integers(0, x.shape[0], 128)
    xb = np.rot90(x[idx], k=i % 4, axes=(1, 2))  # yaw is random anyway; quarter turns are free data
    params, m, v = step(params, m, v, i, jnp.asarray(xb), jnp.asarray(y[idx]))
  return jax.jit(lambda xb: jnp.argmax(net(params, xb), -1))


def _accuracy(labels_of, draw, num_classes, per_class_train, per_class_test, key, steps=800):
  k1, k2 = jax.random.split(key)
  y_tr = np.repeat(np.arange(num_classes), per_class_train)
  y_te = np.repeat(np.arange(num_classes), per_class_test)
  x_tr = _windows(*draw(y_tr, k1), k1)
  x_te = _windows(*draw(y_te, k2), k2)
  predict = _train_classifier(x_tr, y_tr, num_classes, steps=steps)
  pred = np.asarray(predict(jnp.asarray(x_te)))
  wrong = sorted({(int(a), int(b)) for a, b in zip(y_te, pred) if a != b})
  return float(np.mean(pred == y_te)), wrong


def test_shapes_are_distinguishable_in_the_top_view():
  shapes = np.array([i for i in geometry.PICKABLE_SHAPES if assets.SHAPES[i].name != 'small_block'])
  white = assets.TEXTURE_INDEX['white']
  draw = lambda y, key: (jnp.asarray(shapes[y]), jnp.full(y.shape, white))
  acc, wrong = _accuracy(None, draw, len(shapes), 300, 20, jax.random.PRNGKey(11), steps=2500)
  assert acc >= 0.95, (acc, [(assets.SHAPES[shapes[a]].name, assets.SHAPES[shapes[b]].name) for a, b in wrong])


def test_textures_are_distinguishable_in_the_top_view():
  block = assets.SHAPE_INDEX['block']
  draw = lambda y, key: (jnp.full(y.shape, block), jnp.asarray(y))
  acc, wrong = _accuracy(None, draw, assets.NUM_TEXTURES, 40, 15, jax.random.PRNGKey(12))
  assert acc >= 0.95, (acc, [(assets.TEXTURES[a].name, assets.TEXTURES[b].name) for a, b in wrong])


def test_write_png_makes_missing_folders_and_stores_the_pixels(tmp_path):
  import struct
  import zlib
  img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3) * 7
  path = tmp_path / 'new' / 'deeper' / 'fig.png'
  render.write_png(str(path), img)
  data = path.read_bytes()
  assert data[:8] == b'\x89PNG\r\n\x1a\n'
  w, h = struct.unpack('>II', data[16:24])
  assert (w, h) == (3, 2)
  n = struct.unpack('>I', data[33:37])[0]          # the IDAT chunk follows IHDR's 25 bytes
  assert data[37:41] == b'IDAT'
  rows = zlib.decompress(data[41:41 + n])
  stride = 1 + 3 * 3                                  # a filter byte, then RGB
  back = np.stack([np.frombuffer(rows[r * stride + 1:(r + 1) * stride], np.uint8) for r in range(2)])
  np.testing.assert_array_equal(back.reshape(2, 3, 3), img)
