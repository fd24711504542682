"""The models on a TINY config (16x32 images, 2 views, width 32): shapes, padding, gradients, jit/vmap,
the frame-concat switch, guidance batching, and that S and the forward pass never see the target."""
import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdiff_jax import models as models_lib
from cotdiff_jax.diffusion import guidance, losses
from cotdiff_jax.nn import layers, policy, vision
from experiments.configs.model import model_config, validate_model_config

B, L, K = 2, 10, 3


def tiny_cfg(**unet):
  c = model_config('tiny')
  c.height, c.width, c.prompt_len = 16, 32, L
  c.vision.patch = 4
  c.prompt.max_images = 3
  c.diffusion.num_steps = 20
  c.policy.conv_widths = (8, 16)
  # Smallest graphs that still have every kind of part (compile time is this file's cost in CI).
  c.vision.depth, c.prompt.depth, c.abstract.vision_depth, c.abstract.prompt_depth = 0, 0, 0, 0
  c.unet.update(dict(mults=(1,), attn_levels=(0,)), **unet)
  c.diffusion.residual = c.unet.frame_concat  # the residual signal is added to the concatenated frame
  validate_model_config(c)
  return c


def random_params(m, key):
  """Parameters of init's shapes without compiling init (CI time): LayerNorm/GroupNorm scales near 1,
  everything else small and non-zero, so zero-initialised output layers hide no gradient."""
  shapes = jax.eval_shape(m.init, jax.random.PRNGKey(0))
  flat, tree = jax.tree_util.tree_flatten_with_path(shapes)
  # numpy on the host: one jax.random call per leaf shape would compile hundreds of tiny programs.
  rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2 ** 30)))
  out = []
  for path, s in flat:
    base = 1.0 if jax.tree_util.keystr(path).endswith("['scale']") else 0.0
    out.append(jnp.asarray(base + 0.1 * rng.standard_normal(s.shape), s.dtype))
  return tree.unflatten(out)


@pytest.fixture(scope='module')
def setup():
  m = models_lib.make_models(tiny_cfg())
  return m, random_params(m, jax.random.PRNGKey(1))


def images(key, b=B):
  return jax.random.randint(key, (b, 2, 16, 32, 3), 0, 256).astype(jnp.uint8)


def make_prompt(key, n_real=(6, 4)):
  k1, k2 = jax.random.split(key)
  tokens = np.array(jax.random.randint(k1, (B, L), 3, 20))
  img_ref = np.full((B, L), -1, np.int32)
  mask = np.zeros((B, L), bool)
  for b, n in enumerate(n_real):
    mask[b, :n] = True
    tokens[b, n:] = 0
    tokens[b, 1] = 1; img_ref[b, 1] = 1 + b       # an object crop
    tokens[b, 3] = 1; img_ref[b, 3] = 0           # the goal scene
  bank = jax.random.randint(k2, (B, K, 2, 16, 32, 3), 0, 256).astype(jnp.uint8)
  return models_lib.Prompt(jnp.asarray(tokens), jnp.asarray(img_ref), jnp.asarray(mask), bank,
                           jnp.ones((B, K), bool))


def batch(key):
  k = jax.random.split(key, 4)
  return {'x0': images(k[0]), 'xi': images(k[1]), 'xnext': images(k[2])}, make_prompt(k[3])


def forward_all(m, params, data, prompt, t, x_t):
  pp = params['planner']
  cond = m.condition(pp, data['x0'], data['xi'], prompt)
  return {'z_align': cond.z_align, 'prompt_tokens': cond.prompt_tokens,
          'mask': m.mask_logits(pp, cond.z_align),
          'unet': m.unet_cond(pp, x_t, t, data['xi'], cond, 0),
          'policy': m.policy_apply(params['policy'], data['xi'], data['xnext']),
          'abstract': m.abstract_apply(params['abstract'], data['xi'], prompt)}


def unet_out(m, pp, data, prompt, x_t, t, drop=None):
  """E's forward output with S's condition (and the goal-scene and x_0 planes, when the config has them)."""
  cond = m.condition(pp, data['x0'], data['xi'], prompt)
  return m.unet_cond(pp, x_t, t, data['xi'], cond, 0, drop=drop)


@pytest.fixture(scope='module')
def outputs(setup):
  m, params = setup
  data, prompt = batch(jax.random.PRNGKey(2))
  t = jnp.array([3, 17])
  x_t = jax.random.normal(jax.random.PRNGKey(3), (B, 2, 16, 32, 3))
  fn = jax.jit(lambda p, d, pr, tt, x: forward_all(m, p, d, pr, tt, x))
  return fn, (data, prompt, t, x_t), fn(params, data, prompt, t, x_t)


def test_shapes_and_dtypes(setup, outputs):
  m, params = setup
  out = outputs[2]
  d = m.cfg.token_width
  assert out['z_align'].shape == (B, 2 * 4 * 8, d)
  assert out['prompt_tokens'].shape == (B, L, d)
  assert out['mask'].shape == (B, 2, 4, 8) and out['mask'].dtype == jnp.float32
  assert out['unet'].shape == (B, 2, 16, 32, 3) and out['unet'].dtype == jnp.float32
  bx, by = m.cfg.policy.bins_x, m.cfg.policy.bins_y
  maps = {'policy': m.cfg.policy.get('heatmap_width', 0) > 0, 'abstract': m.cfg.abstract.get('spatial', False)}
  for head in ('policy', 'abstract'):
    want = {'x0': (B, bx), 'y0': (B, by), 'yaw0': (B, 36), 'x1': (B, bx), 'y1': (B, by), 'yaw1': (B, 36)}
    if maps[head]:   # a heatmap head also gives its joint pick / place maps, for separated decoding
      want['xy_maps'] = (B, bx, by, 2)
    assert {k: v.shape for k, v in out[head].items()} == want
  act = m.decode(out['policy'])
  assert act.shape == (B, 6) and act.dtype == jnp.float32
  assert np.all((act[:, 0] >= 0.25) & (act[:, 0] <= 0.75) & (act[:, 1] >= -0.5) & (act[:, 1] <= 0.5))
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(out))


def test_padding_tokens_change_nothing(setup, outputs):
  m, params = setup
  fn, (data, prompt, t, x_t), ref = outputs
  pad = ~prompt.mask
  junk = models_lib.Prompt(
      tokens=jnp.where(pad, 7, prompt.tokens),           # garbage words ...
      img_ref=jnp.where(pad, 2, prompt.img_ref),         # ... and image refs in the padding
      mask=prompt.mask,
      bank_images=prompt.bank_images,
      bank_mask=prompt.bank_mask)
  junk = junk.replace(tokens=junk.tokens.at[:, -1].set(1))  # a padded IMG token
  # Bank slot 2 is referenced only by padding in example 0: changing its pixels changes nothing.
  junk = junk.replace(bank_images=junk.bank_images.at[0, 2].set(0))
  got = fn(params, data, junk, t, x_t)
  for k in ('z_align', 'prompt_tokens', 'unet', 'abstract'):
    for a, b in zip(jax.tree_util.tree_leaves(ref[k]), jax.tree_util.tree_leaves(got[k])):
      np.testing.assert_allclose(a, b, atol=1e-5, err_msg=k)
  # ... while a real token does change the result (the test can fail).
  real = prompt.replace(tokens=prompt.tokens.at[:, 0].set(9))
  assert float(jnp.abs(fn(params, data, real, t, x_t)['z_align'] - ref['z_align']).max()) > 1e-4


def test_gradients_reach_every_parameter(setup):
  m, params = setup
  data, prompt = batch(jax.random.PRNGKey(4))
  change = jax.random.uniform(jax.random.PRNGKey(5), (B, 2, 16, 32)) > 0.8
  action = jnp.array([[0.3, -0.2, 0.1, 0.6, 0.3, 1.0], [0.5, 0.1, -2.0, 0.4, -0.4, 0.5]])
  sym = jnp.array([4, 1])
  x_t = jax.random.normal(jax.random.PRNGKey(6), (B, 2, 16, 32, 3))

  def loss(p):
    pp = p['planner']
    cond = m.condition(pp, data['x0'], data['xi'], prompt)
    l_mask, _ = losses.mask_loss(m.mask_logits(pp, cond.z_align), change, m.cfg.vision.patch)
    # One UNet call covers both directions (one example each), so both direction embeddings train.
    out = m.unet_cond(pp, x_t, jnp.array([2, 11]), data['xi'], cond, jnp.array([0, 1]))
    l_pol, _ = m.policy_loss(m.policy_apply(p['policy'], data['xi'], data['xnext']), action, sym)
    l_abs, _ = m.policy_loss(m.abstract_apply(p['abstract'], data['xi'], prompt), action, sym)
    return jnp.mean((out - x_t) ** 2) + l_mask + l_pol + l_abs

  grads = jax.jit(jax.grad(loss))(params)
  flat = jax.tree_util.tree_flatten_with_path(grads)[0]
  dead = [jax.tree_util.keystr(k) for k, g in flat if not float(jnp.abs(g).max()) > 0]
  assert not dead, dead
  assert all(np.isfinite(np.asarray(g)).all() for _, g in flat)
  emb = grads['planner']['unet']['direction_embed']['embedding']
  assert float(jnp.abs(emb[0]).max()) > 0 and float(jnp.abs(emb[1]).max()) > 0


def test_jit_and_vmap_agree_with_unbatched(setup, outputs):
  m, params = setup
  pp = params['planner']
  _, (data, prompt, t, x_t), ref = outputs

  @jax.jit
  def single(x0, xi, pr, tt, xt):
    add = lambda a: a[None]
    pr1 = jax.tree_util.tree_map(add, pr)
    cond = m.condition(pp, add(x0), add(xi), pr1)
    out = m.unet_cond(pp, add(xt), add(tt), add(xi), cond, 0)
    return cond.z_align[0], out[0]

  one = [single(data['x0'][i], data['xi'][i], jax.tree_util.tree_map(lambda a: a[i], prompt), t[i], x_t[i])
         for i in range(B)]
  vm = jax.jit(jax.vmap(single))(data['x0'], data['xi'], prompt, t, x_t)
  for j, name in enumerate(('z_align', 'unet')):
    np.testing.assert_allclose(vm[j], jnp.stack([o[j] for o in one]), atol=1e-4)
    np.testing.assert_allclose(ref[name], vm[j], atol=1e-4)


def test_frame_concat_switch_changes_input_channels_only():
  planner = lambda frame: models_lib.make_models(
      tiny_cfg(frame_concat=frame, scene_concat=False, start_concat=False)).init_planner
  on = jax.eval_shape(planner(True), jax.random.PRNGKey(0))
  off = jax.eval_shape(planner(False), jax.random.PRNGKey(0))
  flat_on = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_flatten_with_path(on)[0]}
  flat_off = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_flatten_with_path(off)[0]}
  assert flat_on.keys() == flat_off.keys()
  diff = {k for k in flat_on if flat_on[k] != flat_off[k]}
  key = "['unet']['conv_in']['kernel']"
  assert diff == {key}
  s = tiny_cfg().unet.stem ** 2
  assert flat_on[key][2] == 6 * s and flat_off[key][2] == 3 * s
  assert flat_on[key][3] == flat_off[key][3]


def test_forward_prediction_sees_target_only_through_noised_input(setup):
  m, params = setup
  pp = params['planner']
  data, prompt = batch(jax.random.PRNGKey(9))
  f = lambda a: layers.to_unit_range(a)
  x0, xi, xnext = f(data['x0']), f(data['xi']), f(data['xnext'])
  t = jnp.array([5, 15])
  xt_f = jax.random.normal(jax.random.PRNGKey(10), xi.shape)
  xt_b = jax.random.normal(jax.random.PRNGKey(11), xi.shape)

  def outs(xnext_, xt_f_):
    o_f, o_b = losses.eq2_predictions(m, pp, x0, xi, xnext_, prompt, t, xt_f_, xt_b)
    return jnp.stack([jnp.sum(o_f ** 2), jnp.sum(o_b ** 2)])

  # One compiled reverse pass for both outputs: rows are (forward, backward).
  jac_target, jac_xt = jax.jit(jax.jacrev(outs, argnums=(0, 1)))(xnext, xt_f)
  assert float(jnp.abs(jac_target[0]).max()) == 0.0
  assert float(jnp.abs(jac_xt[0]).max()) > 0.0
  assert float(jnp.abs(jac_target[1]).max()) > 0.0  # the backward pass conditions on x_{i+1}
  # S has no argument through which a target could enter.
  import inspect
  assert list(inspect.signature(m.align_apply).parameters) == ['params', 'x0', 'xi', 'prompt']


def test_guided_unet_weight_one_equals_conditional(setup, outputs):
  m, params = setup
  pp = params['planner']
  _, (data, prompt, t, x_t), ref = outputs
  cond = models_lib.Condition(ref['z_align'], ref['prompt_tokens'], prompt.mask, m.scene(prompt),
                              m.start(data['x0']))
  pats = guidance.drop_patterns(m.cfg.diffusion.guidance_levels)

  @jax.jit
  def run(w):
    return guidance.guided(m.denoiser(pp, cond, data['xi']), pats, w)(x_t, t)

  np.testing.assert_allclose(run(jnp.ones(len(pats) - 1)), ref['unet'], atol=1e-4)
  assert float(jnp.abs(run(jnp.full(len(pats) - 1, 3.0)) - ref['unet']).max()) > 1e-3


def test_policy_yaw_symmetry_and_decode(setup):
  m, _ = setup
  layout = m.layout
  action = jnp.array([[0.41, 0.13, 0.2, 0.62, -0.31, 1.1]] * 3)
  shifted = action.at[:, 5].add(jnp.pi / 2).at[:, 2].add(-jnp.pi / 2)  # quarter turns
  # Logits that put all mass on the bins of `action`.
  logits = {k: 50.0 * jax.nn.one_hot(policy.to_bin(action[:, i], *layout[k]), layout[k][2])
            for i, k in enumerate(policy.ACTION_KEYS)}
  dec = m.decode(logits)
  bx, by = layout['x0'][2], layout['y0'][2]
  assert np.all(np.abs(np.asarray(dec - action)[:, [0, 3]]) <= 0.5 * 0.5 / bx + 1e-6)
  assert np.all(np.abs(np.asarray(dec - action)[:, [1, 4]]) <= 0.5 * 1.0 / by + 1e-6)
  sym = jnp.array([4, 1, 0])
  # Symmetric targets: for order 4 a quarter-turn-shifted action is the same target; order 1 it is not.
  ce = jax.jit(lambda a: jax.vmap(lambda a1, s1, l1: m.policy_loss(
      jax.tree_util.tree_map(lambda x: x[None], l1), a1[None], s1[None])[1]['ce_yaw1'])(a, sym, logits))
  base, moved = ce(action), ce(shifted)
  assert abs(float(moved[0] - base[0])) < 1e-4          # order 4: a quarter turn is the same target
  assert float(moved[1]) > float(base[1]) + 1.0          # order 1: it is not
  assert float(moved[2]) == 0.0 and float(base[2]) == 0.0  # round shapes: yaw carries no loss
  t = policy.yaw_target(jnp.array([0.3]), jnp.array([3]), 36)
  assert int((t > 0).sum()) == 3 and abs(float(t.sum()) - 1) < 1e-6


def test_pool_mask_and_mask_loss():
  pm = jnp.zeros((1, 2, 8, 8), bool).at[0, 1, :4, :2].set(True)
  pooled = vision.pool_mask(pm, 4)
  assert pooled.shape == (1, 2, 2, 2)
  np.testing.assert_allclose(pooled[0, 1], [[0.5, 0.0], [0.0, 0.0]])
  assert float(pooled[0, 0].sum()) == 0.0
  good = jnp.where(pooled > 0, 5.0, -5.0)
  assert float(losses.mask_loss(good, pm, 4)[0]) < float(losses.mask_loss(-good, pm, 4)[0])
  assert float(losses.mask_loss(good, pm, 4)[1]['mask_iou']) == 1.0
  # A patch with 1/8 of its pixels changed is a target; one with a single pixel (1/16) is not.
  few = jnp.zeros((1, 1, 4, 4), bool).at[0, 0, 0, :2].set(True)
  assert float(vision.patch_change_target(few, 4)[0, 0, 0, 0]) == 1.0
  assert float(vision.patch_change_target(few.at[0, 0, 0, 1].set(False), 4).sum()) == 0.0


def test_config_validation_names_field():
  c = model_config('gpu')
  c.unet.heads = 7
  with pytest.raises(ValueError, match='unet.heads'):
    validate_model_config(c)
  c = model_config('tiny')
  c.diffusion.guidance_weights = (1.0,)
  with pytest.raises(ValueError, match='guidance_weights'):
    validate_model_config(c)
  with pytest.raises(ValueError, match='preset'):
    model_config('huge')
  assert model_config('default').preset == 'gpu'


def test_abstract_width_sets_its_own_token_width_and_absent_means_the_planners():
  """abstract.width widens the baseline (its parameter count can then match the planner + F's); a
  config saved before the key existed builds the model it was trained as."""
  def abstract_shapes(cfg):
    return jax.eval_shape(models_lib.make_models(cfg).init_abstract, jax.random.PRNGKey(0))
  c = model_config('tiny')
  base = abstract_shapes(c)
  old = model_config('tiny')
  del old.abstract['width']
  assert jax.tree.map(lambda x: x.shape, abstract_shapes(old)) == jax.tree.map(lambda x: x.shape, base)
  c.abstract.width = 2 * c.token_width
  wide = abstract_shapes(c)
  assert wide['readout'].shape == (1, 1, 2 * c.token_width)
  assert layers.num_params(wide) > 2 * layers.num_params(base)


@pytest.mark.parametrize('dilations,reach', [((1, 1, 1), 3), ((1, 2, 4, 8), 15)])
def test_heatmap_receptive_field(dilations, reach):
  """Row r of the pick-x logits depends on exactly the input rows within the convs' reach of r (one bin
  per pixel, so the resize is the identity): the reach the dilations are chosen for."""
  h, w, r = 40, 16, 20
  net = policy.TopHeatmap(8, h, w, dilations=dilations)
  x = jax.random.normal(jax.random.PRNGKey(0), (1, h, w, 6))
  params = net.init(jax.random.PRNGKey(1), x)
  g = jax.grad(lambda x: net.apply(params, x)['x0'][0, r])(x)
  rows = np.nonzero(np.abs(np.asarray(g[0])).sum(axis=(1, 2)) > 0)[0]
  assert rows.min() == r - reach and rows.max() == r + reach


def test_patch_pointer_scores_the_pixels_under_each_token():
  """Token k of an h x w grid scores exactly the p x p pixels of patch k (row-major), so the abstract
  baseline's pick / place maps point where its top-view tokens sit."""
  p, h, w, d = 4, 3, 5, 8
  net = policy.PatchPointer(p)
  tokens = jnp.zeros((1, h * w, d))
  params = net.init(jax.random.PRNGKey(0), tokens, h * p, w * p)
  k = 7                                                    # row 1, column 2 of the token grid
  g = jax.grad(lambda t: net.apply(params, t, h * p, w * p)[0, 1 * p + 2, 2 * p + 3, 0])(
      jax.random.normal(jax.random.PRNGKey(1), (1, h * w, d)))
  touched = np.nonzero(np.abs(np.asarray(g[0])).sum(-1) > 0)[0]
  assert touched.tolist() == [k]
  logits = policy.pick_place_logits(jnp.zeros((2, h * p, w * p, 2)).at[:, 5, 9, 1].set(50.0), h * p, w * p)
  assert int(jnp.argmax(logits['x1'][0])) == 5 and int(jnp.argmax(logits['y1'][0])) == 9


def _small_decode_grid():
  """A 6 x 8 bin layout and its cell centres (row-major), small enough to brute-force every pair."""
  bx, by = 6, 8
  layout = {'x0': (0.0, 0.6, bx), 'x1': (0.0, 0.6, bx), 'y0': (-0.4, 0.4, by), 'y1': (-0.4, 0.4, by),
            'yaw0': (-np.pi, np.pi, 4), 'yaw1': (-np.pi, np.pi, 4)}
  cx = 0.0 + (np.arange(bx) + 0.5) * 0.6 / bx
  cy = -0.4 + (np.arange(by) + 0.5) * 0.8 / by
  return bx, by, layout, cx, cy, np.stack(np.meshgrid(cx, cy, indexing='ij'), -1).reshape(-1, 2)


def test_separated_decode_is_the_best_pair_far_enough_apart():
  """policy.decode with a separation: the (pick, place) cell pair of highest joint log-probability among
  pairs at least that far apart, checked against every pair of cells by brute force (the maps are small
  enough that the top-k candidates are all cells); both maps peaking on one cell give a pick-place
  that is not a no-op; separation 0 is the per-coordinate argmax."""
  bx, by, layout, cx, cy, cells = _small_decode_grid()
  maps = jax.random.normal(jax.random.PRNGKey(0), (5, bx, by, 2)) * 2.0
  maps = maps.at[0, 2, 3, :].set(9.0)                      # episode 0: both maps peak on one cell
  logits = {'yaw0': jnp.zeros((5, 4)), 'yaw1': jnp.zeros((5, 4))}
  logits.update(policy.pick_place_logits(maps, bx, by))   # bins = pixels: its xy_maps are `maps`
  sep = 0.25
  got = np.asarray(policy.decode(logits, layout, sep))
  for b in range(5):
    lp = [np.asarray(jax.nn.log_softmax(maps[b, ..., i].reshape(-1))) for i in range(2)]
    score = lp[0][:, None] + lp[1][None, :]
    far = np.linalg.norm(cells[:, None] - cells[None], axis=-1) >= sep
    i, j = np.unravel_index(np.argmax(np.where(far, score, -np.inf)), score.shape)
    np.testing.assert_allclose(got[b, [0, 1]], cells[i], atol=1e-6)
    np.testing.assert_allclose(got[b, [3, 4]], cells[j], atol=1e-6)
  assert np.linalg.norm(got[0, :2] - got[0, 3:5]) >= sep
  plain = np.asarray(policy.decode(logits, layout))
  np.testing.assert_allclose(plain[0, [0, 1, 3, 4]], [cx[2], cy[3], cx[2], cy[3]], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(policy.decode(logits, layout, 0.0)), plain)
  # A quarter turn in place is a rotation, not a no-op: its xy stay per coordinate.
  turned = dict(logits, yaw1=jnp.zeros((5, 4)).at[:, 1].set(5.0))
  got = np.asarray(policy.decode(turned, layout, sep))
  np.testing.assert_array_equal(got[:, [0, 1, 3, 4]], plain[:, [0, 1, 3, 4]])


def test_retry_decode_avoids_every_tried_pick_and_place():
  """policy.decode with `avoid`: rows with tried primitives get the best pair (brute force over all cells)
  whose pick and place each lie at least retry_radius from every tried pick / place, separation still
  applying; rows with none, a radius of 0 or no avoid at all are decoded as before."""
  bx, by, layout, cx, cy, cells = _small_decode_grid()
  maps = jax.random.normal(jax.random.PRNGKey(3), (4, bx, by, 2)) * 2.0
  logits = {'yaw0': jnp.zeros((4, 4)), 'yaw1': jnp.zeros((4, 4))}
  logits.update(policy.pick_place_logits(maps, bx, by))
  sep, radius = 0.15, 0.12
  before = np.asarray(policy.decode(logits, layout, sep))
  # Row 0 tried its own decoded primitive, row 1 two others, rows 2 and 3 nothing.
  pick = np.zeros((4, 2, 2), np.float32); place = np.zeros((4, 2, 2), np.float32)
  mask = np.zeros((4, 2), bool)
  pick[0, 1], place[0, 1], mask[0, 1] = before[0, :2], before[0, 3:5], True
  pick[1] = [[0.05, -0.35], [0.35, 0.05]]; place[1] = [[0.55, 0.35], [0.25, -0.15]]; mask[1] = True
  avoid = (jnp.asarray(pick), jnp.asarray(place), jnp.asarray(mask))
  got = np.asarray(policy.decode(logits, layout, sep, avoid, radius))
  for b in (0, 1):
    lp = [np.asarray(jax.nn.log_softmax(maps[b, ..., i].reshape(-1))) for i in range(2)]
    score = lp[0][:, None] + lp[1][None, :]
    far = np.linalg.norm(cells[:, None] - cells[None], axis=-1) >= sep
    near = lambda tried: (np.linalg.norm(cells[:, None] - tried[mask[b]][None], axis=-1) < radius).any(-1)
    ok = far & ~near(pick[b])[:, None] & ~near(place[b])[None, :]
    i, j = np.unravel_index(np.argmax(np.where(ok, score, -np.inf)), score.shape)
    np.testing.assert_allclose(got[b, [0, 1]], cells[i], atol=1e-6)
    np.testing.assert_allclose(got[b, [3, 4]], cells[j], atol=1e-6)
  assert np.linalg.norm(got[0, :2] - before[0, :2]) >= radius
  np.testing.assert_array_equal(got[2:], before[2:])
  np.testing.assert_array_equal(np.asarray(policy.decode(logits, layout, sep, avoid, 0.0)), before)
  np.testing.assert_array_equal(np.asarray(policy.decode(logits, layout, sep, None, radius)), before)


def test_push_block_frame_inverts_the_oracles_push_and_decodes_back():
  """push_to_block_frame turns the oracle's push (constraints.push_action) into the block's centre before
  and after, push_from_block_frame turns it back; a head trained in the block frame decodes its cells
  into the env's push, and the retry compares tried pushes with its cells in that frame."""
  from envs.tabletop.tasks import constraints
  rng = np.random.default_rng(0)
  block = rng.uniform([0.55, -0.3], [0.72, 0.3], (32, 2)).astype(np.float32)
  goal = rng.uniform([0.35, -0.1], [0.47, 0.1], (32, 2)).astype(np.float32)
  goal[0] = block[0] + [-0.01, 0.0]                      # a 1 cm nudge
  act = jax.vmap(constraints.push_action)(jnp.asarray(block), jnp.asarray(goal))
  frame = np.asarray(policy.push_to_block_frame(act))
  np.testing.assert_allclose(frame[:, 0:2], block, atol=1e-6)
  np.testing.assert_allclose(frame[:, 3:5], goal, atol=1e-6)
  np.testing.assert_allclose(np.asarray(policy.push_from_block_frame(jnp.asarray(frame))), act, atol=1e-6)
  assert np.linalg.norm(act[0, 3:5] - act[0, :2]) > 0.05   # the nudge's plate travels past the block

  bx, by, layout, cx, cy, cells = _small_decode_grid()
  maps = jnp.full((2, bx, by, 2), -5.0).at[:, 4, 2, 0].set(5.0).at[:, 1, 2, 1].set(5.0)
  maps = maps.at[:, 1, 6, 1].set(4.0)                    # the place map's second choice
  logits = {'yaw0': jnp.zeros((2, 4)), 'yaw1': jnp.zeros((2, 4))}
  logits.update(policy.pick_place_logits(maps, bx, by))
  cellwise = np.asarray(policy.decode(logits, layout))
  np.testing.assert_allclose(cellwise[0, [0, 1, 3, 4]], [cx[4], cy[2], cx[1], cy[2]], atol=1e-6)
  got = np.asarray(policy.decode(logits, layout, push='block'))
  np.testing.assert_allclose(got, np.asarray(policy.push_from_block_frame(jnp.asarray(cellwise))), atol=1e-6)
  # Row 0 has tried the decoded push (as the env saw it): the retry moves its place to the second choice,
  # which it would not if the tried push (its place 3.5 cm beyond the cell) were compared in the env frame.
  mask = np.array([[True], [False]])
  avoid = (jnp.asarray(got[:, None, 0:2]), jnp.asarray(got[:, None, 3:5]), jnp.asarray(mask))
  retry = np.asarray(policy.decode(logits, layout, 0.0, avoid, 0.03, push='block'))
  back = np.asarray(policy.push_to_block_frame(jnp.asarray(retry)))
  np.testing.assert_allclose(back[0, 3:5], [cx[1], cy[6]], atol=1e-6)
  np.testing.assert_allclose(retry[1], got[1], atol=1e-6)
  # A least block travel: the best pair of cells that far apart in the block frame, and 4.1 cm further
  # apart in the env's (spatula) frame, where the plate's poses straddle the block's centres.
  assert policy.push_cell_separation(0.0, 'spatula') == 0.0
  np.testing.assert_allclose(policy.push_cell_separation(0.01, 'spatula'),
                             0.01 + constraints.PUSH_END_BEYOND - constraints.PUSH_START_AHEAD)
  with pytest.raises(ValueError, match='push must be'):
    policy.push_cell_separation(0.01, 'plate')
  near = {**logits, **policy.pick_place_logits(maps.at[:, 3, 2, 1].set(6.0), bx, by)}   # place 1 cell away
  for frame, travel in (('block', 0.15), ('spatula', 0.15 - 0.041)):
    out = np.asarray(policy.decode(near, layout, travel, push=frame))
    cells_out = np.asarray(policy.push_to_block_frame(jnp.asarray(out))) if frame == 'block' else out
    sep = policy.push_cell_separation(travel, frame)
    want = policy._separated_pick_place(near['xy_maps'], layout, sep)
    np.testing.assert_allclose(cells_out[:, [0, 1, 3, 4]], np.stack([want[k] for k in ('x0', 'y0', 'x1', 'y1')], -1),
                               atol=1e-6)
    assert (np.linalg.norm(cells_out[:, :2] - cells_out[:, 3:5], axis=-1) >= sep - 1e-6).all()


def test_policy_loss_trains_push_episodes_on_block_frame_targets():
  """With push_target 'block' the policy stage's loss sees push transitions' actions in the block frame
  and the others' as they are; with 'spatula' every action as it is."""
  from cotdiff_jax.train import stages
  c = tiny_cfg()
  m = models_lib.make_models(c)
  p = random_params(m, jax.random.PRNGKey(0))['policy']
  rng = np.random.default_rng(1)
  frames = jnp.asarray(rng.integers(0, 255, (2, len(c.views), c.height, c.width, 3), np.uint8))
  action = jnp.asarray([[0.6, 0.1, 0.0, 0.4, 0.0, 0.0]] * 2, jnp.float32)
  batch = {'xi': frames, 'xnext': frames[::-1], 'action': action, 'yaw_symmetry': jnp.zeros((2,), jnp.int32),
           'push': jnp.asarray([True, False])}
  logits = m.policy_apply(p, batch['xi'], batch['xnext'])
  want = jnp.stack([policy.push_to_block_frame(action[0]), action[1]])
  for target, expect in (('block', want), ('spatula', action)):
    c.policy.push_target = target
    loss, _ = stages.make_policy_loss(models_lib.make_models(c))(p, batch, None)
    ref, _ = m.policy_loss(logits, expect, batch['yaw_symmetry'])
    np.testing.assert_allclose(float(loss), float(ref), rtol=1e-5)
  assert not np.allclose(np.asarray(want), np.asarray(action))
  c.policy.push_target = 'plate'
  with pytest.raises(ValueError, match='policy.push_target'):
    validate_model_config(c)


def test_image_grid_tokens_are_local_and_padding_free():
  """prompt.image_grid: each grid token pools only its own cell of one view, padded image slots add
  nothing, and the scene's layout reaches the planner's and the baseline's prompt tokens."""
  from cotdiff_jax.nn import prompt as prompt_nn
  grid = prompt_nn.ImageGrid(2, (4, 8), (2, 4), 8)
  tok = jax.random.normal(jax.random.PRNGKey(0), (1, 2 * 4 * 8, 8))
  gp = grid.init(jax.random.PRNGKey(1), tok)
  ref = grid.apply(gp, tok)
  assert ref.shape == (1, 2 * 2 * 4, 8)
  # Patch (row 1, col 2) of view 1 lies in cell (0, 1) of view 1: only grid token 1*8 + 0*4 + 1 moves.
  moved = grid.apply(gp, tok.at[0, 32 + 1 * 8 + 2].add(jnp.arange(8.0)))  # not a constant: LayerNorm
  changed = np.flatnonzero(np.abs(np.asarray(moved - ref)).max(-1)[0] > 1e-6)
  assert changed.tolist() == [9]

  c = tiny_cfg()
  c.prompt.image_grid = (2, 4)
  validate_model_config(c)
  m = models_lib.make_models(c)
  params = random_params(m, jax.random.PRNGKey(4))
  prompt = make_prompt(jax.random.PRNGKey(5))
  xi = images(jax.random.PRNGKey(6))
  enc = jax.jit(lambda p, pr: m.encode_prompt(p, pr))
  act = jax.jit(lambda p, x, pr: m.abstract_apply(p, x, pr))
  tok, mask = enc(params['planner'], prompt)
  g = 2 * 2 * 4
  assert tok.shape == (B, L + 3 * g, c.token_width) and mask.shape == (B, L + 3 * g)
  # Two real image tokens per prompt (slots 0, 1), the third slot is padding: masked and zero.
  np.testing.assert_array_equal(np.asarray(mask[:, L:]).reshape(B, 3, g).all(-1), [[1, 1, 0]] * B)
  assert float(jnp.abs(tok[:, L + 2 * g:]).max()) == 0.0
  a_ref = act(params['abstract'], xi, prompt)
  # Pixels of a bank slot no valid image token points at (slot 2 in example 0) change nothing ...
  junk = prompt.replace(bank_images=prompt.bank_images.at[0, 2].set(0))
  np.testing.assert_allclose(enc(params['planner'], junk)[0][0], tok[0], atol=1e-5)
  # ... while mirroring the goal scene (same pixels, other places) changes the encoded prompt and the
  # baseline's action: the one-token pool of a scene is nearly blind to this.
  flip = prompt.replace(bank_images=prompt.bank_images.at[:, 0].set(prompt.bank_images[:, 0, :, :, ::-1]))
  assert float(jnp.abs(enc(params['planner'], flip)[0] - tok).max()) > 1e-3
  a_flip = act(params['abstract'], xi, flip)
  assert max(float(jnp.abs(a_flip[k] - a_ref[k]).max()) for k in a_ref) > 1e-4


def test_spatial_align_lands_on_its_patch_and_drops_with_align():
  """unet.spatial_align: a change of z_align at one patch moves E's output mostly at that patch's pixels,
  and dropping 'align' (guidance, the SuSIE rows) removes z_align's effect entirely."""
  c = tiny_cfg()
  c.unet.spatial_align = True
  validate_model_config(c)
  m = models_lib.make_models(c)
  pp = random_params(m, jax.random.PRNGKey(7))['planner']
  data, prompt = batch(jax.random.PRNGKey(8))
  cond = m.condition(pp, data['x0'], data['xi'], prompt)
  x_t = jax.random.normal(jax.random.PRNGKey(9), (B, 2, 16, 32, 3))
  t = jnp.array([3, 17])
  run = jax.jit(lambda za, drop: m.unet_apply(pp, x_t, t, data['xi'], za, cond.prompt_tokens, cond.prompt_mask,
                                              0, drop=drop, scene=cond.scene, start=cond.start))
  keep = jnp.zeros((B, 3), bool)
  ref = run(cond.z_align, keep)
  # Patch (row 0, col 1) of the top view covers pixels [0:4, 4:8] (patch 4).
  za = cond.z_align.at[:, 1].add(3.0 * jax.random.normal(jax.random.PRNGKey(10), (B, c.token_width)))
  delta = np.abs(np.asarray(run(za, keep) - ref))[:, 0].mean(-1)       # [B, 16, 32], top view
  near, far = delta[:, 0:4, 4:8].mean(), delta[:, 8:, 16:].mean()
  assert near > 5 * far, (near, far)
  drop_align = keep.at[:, 1].set(True)
  np.testing.assert_allclose(run(za, drop_align), run(cond.z_align, drop_align), atol=1e-6)


def test_attention_position_tells_equal_pixels_apart_and_starts_inert():
  """unet.attn_pos: attention alone is blind to where a token is (a uniform field stays uniform); with
  the position code the same field comes out position-dependent, and the fresh (zero) projection
  changes nothing, so the switch starts as the model without it."""
  from cotdiff_jax.nn import layers, unet as unet_lib
  code = np.asarray(layers.position_code_2d(4, 8))
  assert code.shape == (32, 24) and np.unique(code.round(5), axis=0).shape[0] == 32
  v, h, w, ch = 2, 4, 8, 16
  x = jnp.ones((B * v, h, w, ch)) * jnp.linspace(-1, 1, ch)            # every pixel the same
  ctx = jax.random.normal(jax.random.PRNGKey(1), (B, 5, 12))
  cmask = jnp.ones((B, 5), bool)
  plain = unet_lib.AttnBlock(heads=2, num_views=v)
  posed = unet_lib.AttnBlock(heads=2, num_views=v, pos=True)
  pp = plain.init(jax.random.PRNGKey(2), x, ctx, cmask)
  qp = posed.init(jax.random.PRNGKey(2), x, ctx, cmask)
  assert 'pos_in' in qp['params'] and 'pos_in' not in pp['params']
  spread = lambda y: float(np.asarray(y).reshape(B, v, h * w, ch).std(axis=2).max())
  assert spread(plain.apply(pp, x, ctx, cmask)) < 1e-5
  shared = {'params': {k: qp['params'][k] for k in pp['params']}}
  np.testing.assert_allclose(posed.apply(qp, x, ctx, cmask), plain.apply(shared, x, ctx, cmask), atol=1e-6)
  trained = jax.tree.map(lambda a: a, qp)
  trained['params']['pos_in']['kernel'] = 0.5 * jax.random.normal(jax.random.PRNGKey(3),
                                                                   qp['params']['pos_in']['kernel'].shape)
  assert spread(posed.apply(trained, x, ctx, cmask)) > 1e-2


def test_attn_pos_planner_runs_and_validates():
  c = tiny_cfg()
  c.unet.attn_pos = True
  validate_model_config(c)
  m = models_lib.make_models(c)
  pp = random_params(m, jax.random.PRNGKey(7))['planner']
  assert any('pos_in' in '/'.join(map(str, k)) for k, _ in jax.tree_util.tree_flatten_with_path(pp)[0])
  # The key absent (a config saved before it existed) means off: no position projection.
  del c.unet['attn_pos']
  validate_model_config(c)
  off = random_params(models_lib.make_models(c), jax.random.PRNGKey(7))['planner']
  assert not any('pos_in' in '/'.join(map(str, k)) for k, _ in jax.tree_util.tree_flatten_with_path(off)[0])


def concat_case(**unet):
  """A tiny planner with the given unet switches, random weights, a batch, a prompt and noisy inputs."""
  m = models_lib.make_models(tiny_cfg(**unet))
  pp = random_params(m, jax.random.PRNGKey(7))['planner']
  data, prompt = batch(jax.random.PRNGKey(8))
  return m, pp, data, prompt, jax.random.normal(jax.random.PRNGKey(9), (B, 2, 16, 32, 3)), jnp.array([3, 17])


def repaint_patch(images):
  """images u8 [B, V, H, W, 3] with the top view inverted at rows 0-3, cols 20-27 only."""
  return images.at[:, 0, 0:4, 20:28].set(255 - images[:, 0, 0:4, 20:28])


def assert_moves_locally(out, ref):
  """E's output moved by a repaint_patch input change: near the patch much more than far from it (the
  token paths see the change too, pooled, so far pixels move a little)."""
  delta = np.abs(np.asarray(out - ref))[:, 0].mean(-1)
  near, far = delta[:, 0:4, 20:28].mean(), delta[:, 10:, 0:10].mean()
  assert near > 5 * far, (near, far)


def test_scene_concat_is_pixel_aligned_part_of_the_prompt():
  """unet.scene_concat: the goal scene joins E's input, so a change of the scene at some pixels moves E's
  output there, and nowhere else much; dropping 'prompt' removes it; a prompt without a scene gives zero
  planes whatever its bank's slot 0 holds; the episode context carries the same planes; an absent key
  means off (3 + 3 input channels, not 3 + 3 + 4)."""
  from cotdiff_jax.nn import unet as unet_lib
  m, pp, data, prompt, x_t, t = concat_case(scene_concat=True, start_concat=False)
  c, stem = m.cfg, m.cfg.unet.stem
  assert pp['unet']['conv_in']['kernel'].shape[2] == (3 + 3 + unet_lib.SCENE_CHANNELS) * stem * stem
  run = jax.jit(lambda pr, drop: unet_out(m, pp, data, prompt=pr, x_t=x_t, t=t, drop=drop))
  keep = jnp.zeros((B, 3), bool)
  moved = prompt.replace(bank_images=prompt.bank_images.at[:, 0].set(repaint_patch(prompt.bank_images[:, 0])))
  assert_moves_locally(run(moved, keep), run(prompt, keep))
  # S reads the prompt too, so z_align changes with it: drop both to see that the planes drop with 'prompt'.
  drop_prompt = keep.at[:, 1:].set(True)
  np.testing.assert_allclose(run(moved, drop_prompt), run(prompt, drop_prompt), atol=1e-6)
  # No scene in the prompt: the planes are zero, whatever slot 0 of the bank holds.
  no_scene = prompt.replace(bank_mask=prompt.bank_mask.at[:, 0].set(False))
  planes = np.asarray(m.scene(no_scene))
  assert planes.shape == (B, 2, 16, 32, unet_lib.SCENE_CHANNELS) and not planes.any()
  assert (np.asarray(m.scene(prompt))[..., 3] == 1).all()
  ctx = m.episode_context(pp, data['x0'], prompt)
  np.testing.assert_array_equal(m.condition(pp, None, data['xi'], None, ctx).scene, m.scene(prompt))
  del c.unet['scene_concat']
  validate_model_config(c)
  off = jax.eval_shape(models_lib.make_models(c).init, jax.random.PRNGKey(0))['planner']
  assert off['unet']['conv_in']['kernel'].shape[2] == 6 * stem * stem
  assert models_lib.make_models(c).scene(prompt) is None


def test_start_concat_is_pixel_aligned_part_of_align():
  """unet.start_concat: x_0 joins E's input after the scene, so a change of x_0 at some pixels moves E's
  output there, and nowhere else much; dropping 'align' removes x_0 altogether (S is x_0's other way in);
  the episode context and the SuSIE-style condition (zeros: S is not run) carry its planes; an absent key
  means off."""
  from cotdiff_jax.nn import unet as unet_lib
  m, pp, data, prompt, x_t, t = concat_case(start_concat=True)
  c, stem = m.cfg, m.cfg.unet.stem
  assert pp['unet']['conv_in']['kernel'].shape[2] == (
      3 + 3 + unet_lib.SCENE_CHANNELS + unet_lib.START_CHANNELS) * stem * stem
  run = jax.jit(lambda d, drop: unet_out(m, pp, d, prompt=prompt, x_t=x_t, t=t, drop=drop))
  keep = jnp.zeros((B, 3), bool)
  moved = dict(data, x0=repaint_patch(data['x0']))
  assert_moves_locally(run(moved, keep), run(data, keep))
  drop_align = keep.at[:, 1].set(True)
  np.testing.assert_allclose(run(moved, drop_align), run(data, drop_align), atol=1e-6)
  ctx = m.episode_context(pp, data['x0'], prompt)
  np.testing.assert_allclose(m.condition(pp, None, data['xi'], None, ctx).start,
                             np.asarray(data['x0'], np.float32) / 127.5 - 1.0, atol=1e-6)
  blind = m.condition_without_align(pp, data['xi'], prompt, ctx).start
  assert blind.shape == (B, 2, 16, 32, unet_lib.START_CHANNELS) and not np.asarray(blind).any()
  del c.unet['start_concat']
  validate_model_config(c)
  assert models_lib.make_models(c).start(data['x0']) is None
  off = jax.eval_shape(models_lib.make_models(c).init, jax.random.PRNGKey(0))['planner']
  assert off['unet']['conv_in']['kernel'].shape[2] == (3 + 3 + unet_lib.SCENE_CHANNELS) * stem * stem


def test_start_concat_words_show_x0_only_to_prompts_that_have_them():
  """unet.start_concat_words: x_0's planes reach E in an episode whose prompt has one of the words and
  are zeros in the others, so there a change of x_0 reaches E only through S; init_from lets the words
  differ (a gate on an input, not a parameter); a word outside the vocabulary is refused by name."""
  from cotdiff_jax.train import loop
  from envs.tabletop import prompts
  m, pp, data, prompt, x_t, t = concat_case(start_concat=True, start_concat_words=('restore',))
  rid = prompts.word_id('restore')
  tokens = jnp.where(prompt.tokens == rid, rid + 1, prompt.tokens).at[0, 0].set(rid)
  prompt = models_lib.Prompt(tokens, prompt.img_ref, prompt.mask, prompt.bank_images, prompt.bank_mask)
  planes = np.asarray(m.start(data['x0'], prompt))
  np.testing.assert_allclose(planes[0], np.asarray(data['x0'][0], np.float32) / 127.5 - 1.0, atol=1e-6)
  assert not planes[1].any()
  np.testing.assert_array_equal(m.episode_context(pp, data['x0'], prompt).start, planes)
  with pytest.raises(ValueError, match='pass it'):
    m.start(data['x0'])
  always = models_lib.make_models(tiny_cfg(start_concat=True))   # the same weights, x_0 shown to every prompt
  keep = jnp.zeros((B, 3), bool)
  out = np.asarray(unet_out(m, pp, data, prompt, x_t, t, keep))
  ref = np.asarray(unet_out(always, pp, data, prompt, x_t, t, keep))
  np.testing.assert_allclose(out[0], ref[0], atol=1e-6)
  assert np.abs(out[1] - ref[1]).max() > 1e-4
  cond = always.condition(pp, data['x0'], data['xi'], prompt)
  blank = always.unet_cond(pp, x_t, t, data['xi'], cond.replace(start=cond.start.at[1].set(0.0)), 0, drop=keep)
  np.testing.assert_allclose(out[1], np.asarray(blank)[1], atol=1e-6)
  free = lambda c: loop._without_free_model_fields(dict(model_config=c.to_dict()))
  assert free(m.cfg) == free(always.cfg)
  with pytest.raises(ValueError, match='unet.start_concat_words'):
    tiny_cfg(start_concat=True, start_concat_words=('nosuchword',))


def test_grown_weights_compute_what_the_old_model_did():
  """train/grow: weights trained without some inert switches, grown into a model with them on, give the
  old model's output exactly (new parts start inert; the old x_0 channels move behind the new scene
  channels); a shape growing does not explain is refused."""
  from cotdiff_jax.train import grow
  old_on, new_on = ('start_concat',), ('attn_pos', 'scene_concat', 'start_concat')
  switches_of = lambda on: {s: s in on for s in grow.GROWABLE}
  old_cfg, new_cfg = tiny_cfg(**switches_of(old_on)), tiny_cfg(**switches_of(new_on))
  old_m, new_m = models_lib.make_models(old_cfg), models_lib.make_models(new_cfg)
  old_pp = random_params(old_m, jax.random.PRNGKey(11))['planner']
  switches = grow.grown_switches(old_cfg.to_dict(), new_cfg.to_dict())
  assert switches == tuple(s for s in new_on if s not in old_on)
  assert grow.grown_switches(new_cfg.to_dict(), old_cfg.to_dict()) == ()
  fresh = new_m.init(jax.random.PRNGKey(0), trees=('planner',))['planner']
  loaded = jax.tree.map(np.asarray, old_pp)
  pp = grow.grow_params(fresh, loaded, new_cfg.to_dict(), switches)
  data, prompt = batch(jax.random.PRNGKey(12))
  x_t = jax.random.normal(jax.random.PRNGKey(13), (B, 2, 16, 32, 3))
  t = jnp.array([3, 17])
  ref = jax.jit(lambda p: unet_out(old_m, p, data, prompt, x_t, t))(old_pp)
  assert float(jnp.abs(ref).max()) > 1e-2
  np.testing.assert_allclose(jax.jit(lambda p: unet_out(new_m, p, data, prompt, x_t, t))(pp), ref, atol=1e-5)
  bad = dict(loaded, unet=dict(loaded['unet'], conv_out=dict(loaded['unet']['conv_out'],
                                                            bias=np.zeros(5, np.float32))))
  with pytest.raises(ValueError, match='conv_out'):
    grow.grow_params(fresh, bad, new_cfg.to_dict(), switches)


@pytest.mark.parametrize('dtype', [jnp.float32, jnp.bfloat16])
def test_fused_stem_has_the_conv_stems_parameters_and_function(dtype):
  # stem_impl='fused' is a speed path for the GPU: it must take the same parameter tree (releases load
  # into either) and give the same tokens.
  x = jax.random.uniform(jax.random.PRNGKey(0), (2, 2, 32, 64, 3), minval=-1.0, maxval=1.0)
  conv = vision.VisionEncoder(32, 8, 1, 2, 2, dtype)
  fused = vision.VisionEncoder(32, 8, 1, 2, 2, dtype, stem_impl='fused')
  params = conv.init(jax.random.PRNGKey(1), x)
  chex.assert_trees_all_equal(params, fused.init(jax.random.PRNGKey(1), x))
  want = conv.apply(params, x).astype(jnp.float32)
  got = fused.apply(params, x).astype(jnp.float32)
  tol = 1e-5 if dtype == jnp.float32 else 3e-2
  np.testing.assert_allclose(got, want, atol=tol, rtol=tol)
  assert float(jnp.abs(want).max()) > 0.5  # not a vacuous comparison of zeros


def test_unknown_stem_impl_is_refused_by_name():
  x = jnp.zeros((1, 2, 32, 64, 3))
  with pytest.raises(ValueError, match='stem_impl'):
    vision.VisionEncoder(32, 8, 1, 2, 2, stem_impl='im2col').init(jax.random.PRNGKey(0), x)


@pytest.mark.parametrize('head_width', [12, 16, 20])
def test_padded_fused_attention_matches_flax_attention(head_width):
  # attn_impl='cudnn' pads E's 12- and 20-wide heads to multiples of 8 for cuDNN's fused kernel. On the
  # CPU the same padded call runs through XLA, which checks the padding and the scale against flax.
  r = np.random.default_rng(0)
  # Odd and even query and key lengths: odd ones are padded to even for cuDNN's masked training path.
  for tq, tk in ((7, 9), (8, 9), (7, 10), (8, 10)):
    q, k, v = (jnp.asarray(r.normal(size=(2, n, 3, head_width)), jnp.float32) for n in (tq, tk, tk))
    mask = jnp.asarray(r.random((2, 1, 1, tk)) > 0.3).at[:, :, :, 0].set(True)
    for m in (mask, None):
      want = nn.dot_product_attention(q, k, v, mask=m)
      got = layers.fused_attention(q, k, v, mask=m, implementation=None)
      np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
  with pytest.raises(ValueError, match='attention implementation'):
    layers.attention_fn('flash')


# tests/conftest.py pins the suite to the CPU unless JAX_PLATFORMS is set, so on a GPU machine this runs
# only as `JAX_PLATFORMS=cuda python3 -m pytest ...` (session 47's device call skipped it without that).
@pytest.mark.skipif(jax.default_backend() != 'gpu',
                    reason="cuDNN's fused kernel runs on an NVIDIA GPU only (on one, set JAX_PLATFORMS=cuda)")
def test_cudnn_attention_matches_xla_attention_forward_and_backward():
  # The gpu train preset trains E through cuDNN's kernel, and every evaluation runs XLA's: the two must
  # agree, values and gradients, at E's shapes (256 pixel queries; 256 + 33 keys, some masked out).
  r = np.random.default_rng(0)
  for head_width, tk in ((12, 256), (20, 289)):
    q, k, v = (jnp.asarray(r.normal(size=(4, n, 4, head_width)), jnp.bfloat16) for n in (256, tk, tk))
    mask = jnp.asarray(r.random((4, 1, 1, tk)) > 0.2).at[:, :, :, 0].set(True)

    def loss(q, k, v, fn):
      return (fn(q, k, v, mask=mask).astype(jnp.float32) ** 2).mean()

    for argnums in (None, (0, 1, 2)):
      got = (layers.fused_attention(q, k, v, mask=mask) if argnums is None else
             jax.grad(loss, argnums)(q, k, v, layers.fused_attention))
      want = (nn.dot_product_attention(q, k, v, mask=mask) if argnums is None else
              jax.grad(loss, argnums)(q, k, v, nn.dot_product_attention))
      for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        g, w = np.asarray(g, np.float32), np.asarray(w, np.float32)
        np.testing.assert_allclose(g, w, atol=0.02 * np.abs(w).max() + 1e-6)


def test_fused_attention_hands_cudnn_shapes_it_accepts(monkeypatch):
  # cuDNN's checks (run only on a GPU) refuse a mask broadcast along Tq or Tk (flax hands attention_fn
  # [B, 1, 1, Tk] key masks) and, when training with a mask, odd sequence lengths; the H200 bench of
  # session 45 failed on each in turn.
  seen = {}

  def record(query, key, value, mask=None, **kw):
    seen.update(q=query.shape, k=key.shape, mask=None if mask is None else mask.shape)
    return jnp.zeros(query.shape, query.dtype)

  monkeypatch.setattr(jax.nn, 'dot_product_attention', record)
  q, k = jnp.zeros((2, 289, 3, 12)), jnp.zeros((2, 7, 3, 12))
  out = layers.fused_attention(q, k, k, mask=jnp.ones((2, 1, 1, 7), bool))
  assert seen == dict(q=(2, 290, 3, 16), k=(2, 8, 3, 16), mask=(2, 1, 290, 8))
  assert out.shape == q.shape
  layers.fused_attention(q, k, k)   # unmasked, cuDNN takes odd lengths: only the heads are padded
  assert seen == dict(q=(2, 289, 3, 16), k=(2, 7, 3, 16), mask=None)
