"""The step selector (nn/selector.py): decoding, its loss, the 'select' stage that grows it onto trained
weights and trains it alone, and evaluation's refusal of a planner without one (CPU, tiny)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdiff_jax import models as models_lib
from cotdiff_jax.nn import selector
from cotdiff_jax.train import loop, optim, release, source, stages, state as state_lib
from envs.tabletop import prompts
from experiments.configs import train as T
from tests.test_training import _fake_ckpt, tiny


def _subprompt(obj, base, length=8):
  return tuple(np.asarray(x) for x in prompts.build('put {obj} into {base} .', length,
                                                    images=dict(obj=obj, base=base)))


def _logits_for(tokens, img_ref, vocab, slots, scale=30.0):
  words = scale * jax.nn.one_hot(tokens, vocab)
  ref = scale * jax.nn.one_hot(np.clip(img_ref, 0, slots - 1), slots)
  return {'tokens': jnp.asarray(words), 'ref': jnp.asarray(ref)}


def test_decoding_gives_the_subprompt_back_and_the_loss_scores_it():
  assert (selector.PAD, selector.IMG) == (prompts.PAD, prompts.IMG)
  tokens, ref, mask = (x[None] for x in _subprompt(3, 1))
  assert mask.sum() < mask.size, 'the sub-prompt is padded: decoding must cut at the first PAD'
  logits = _logits_for(tokens, ref, vocab=40, slots=5)
  got = selector.decode_subprompt(logits)
  for g, want in zip(got, (tokens, ref, mask)):
    np.testing.assert_array_equal(np.asarray(g), want)
  loss, m = selector.selector_loss(logits, tokens, ref, mask)
  assert float(loss) < 1e-3 and float(m['exact']) == 1.0 and float(m['ref_acc']) == 1.0
  # The right words with one object wrong: every word right, half the slots, no whole sub-prompt.
  _, wrong_ref, _ = (x[None] for x in _subprompt(2, 1))
  loss2, m2 = selector.selector_loss(_logits_for(tokens, wrong_ref, 40, 5), tokens, ref, mask)
  assert float(m2['word_acc']) == 1.0 and float(m2['ref_acc']) == 0.5 and float(m2['exact']) == 0.0
  assert float(loss2) > 10.0
  # An empty slot is never pointed at, whatever its logit.
  masked = selector.StepSelector(8, 40, 1, 2)
  b, d = 1, 16
  z, p, bank = jnp.ones((b, 4, d)), jnp.ones((b, 3, d)), jax.random.normal(jax.random.key(0), (b, 5, d))
  bank_mask = jnp.array([[True, True, False, True, False]])
  params = masked.init(jax.random.key(1), z, p, jnp.ones((b, 3), bool), bank, bank_mask)
  out = masked.apply(params, z, p, jnp.ones((b, 3), bool), bank, bank_mask)
  assert np.all(np.asarray(out['ref'])[..., [2, 4]] == selector.NEG)
  # Scored up to the oracle's tie-break: the object may be any that `allowed` marks, the rest must match.
  target = tuple(jnp.asarray(x) for x in (tokens, ref, mask))
  np.testing.assert_array_equal(np.asarray(selector.first_image_slot(*target)), [3])
  allowed = jnp.zeros((1, 5), bool).at[0, jnp.array([2, 3])].set(True)
  for obj, base, ok in ((3, 1, True), (2, 1, True), (4, 1, False), (2, 4, False)):
    pred = tuple(jnp.asarray(x)[None] for x in _subprompt(obj, base))
    assert bool(selector.right_up_to_order(pred, target, allowed)[0]) == ok, (obj, base)
  from envs.tabletop import config as envcfg
  biggest = max(1 + s['pickable'] + s['fixture'] for s in envcfg.FAMILY_SLOTS.values())
  assert biggest <= selector.MAX_SLOTS, 'every family bank fits the slot embedding'


def _fixed_batch(c, model_cfg, slots=4):
  """A synthetic transition batch whose sub-prompt names the bank slots that the bank's images mark: the
  object to move is the white image, its base the grey one, the other slots dark noise; which slots
  those are varies between examples, so only reading the images gets them right."""
  src = source.make_source(c, c.per_device_batch)
  batch = dict(jax.device_get(src.batch(0)))
  b = batch['xi'].shape[0]
  shape = batch['bank_images'].shape
  bank = np.asarray(jax.random.randint(jax.random.key(5), (b, slots) + shape[2:], 0, 60)).astype(np.uint8)
  subs = []
  for i in range(b):
    obj, base = 1 + i % (slots - 1), 1 + (i + 1) % (slots - 1)
    bank[i, obj], bank[i, base] = 250, 160
    subs.append(_subprompt(obj, base, model_cfg.selector.length))
  batch['bank_images'], batch['bank_mask'] = bank, np.ones((b, slots), bool)
  for k, field in enumerate(('sub_tokens', 'sub_img_ref', 'sub_mask')):
    batch[field] = np.stack([s[k] for s in subs])
  return batch


def test_select_stage_grows_a_selector_onto_trained_weights_and_trains_only_it(tmp_path):
  old = tiny(tmp_path / 'a')
  old.diffusion.variant = 'susie_subprompt'
  models_old = models_lib.make_models(T.resolve(old))
  shapes = jax.eval_shape(lambda: stages.init_params(models_old, jax.random.key(3), 'diffusion'))
  leaves, tree = jax.tree.flatten(shapes)
  # Weights that vary within each leaf (constant ones make every bank image look alike to the head),
  # drawn on the host: an init compile per tree is this file's cost in CI.
  rng = np.random.default_rng(0)
  trained = tree.unflatten([rng.normal(0.0, 0.1, l.shape).astype(l.dtype) for l in leaves])
  _fake_ckpt(tmp_path / 'ck', 'diffusion', old, trained)
  release.export(str(tmp_path / 'ck'), str(tmp_path / 'rel'), dtype='float32')

  _, c = T.pipeline_stage(tiny(tmp_path / 'b'), 'select')
  with pytest.raises(ValueError, match='init_from'):
    T.validate(c, 'select')
  c.init_from = str(tmp_path / 'rel')
  T.validate(c, 'select')
  assert c.model.selector.depth >= 1 and c.diffusion.variant == 'susie_subprompt'
  model_cfg = T.resolve(c)
  models = models_lib.make_models(model_cfg)
  meta = loop.stage_meta(c, 'select', model_cfg, c.per_device_batch)
  params, trainable, notes = loop.init_stage_params(c, 'select', models, model_cfg, meta)
  assert notes['steps_before'] == 1
  assert set(params) == set(trained) | {'selector'}
  for k in trained:
    for x, y in zip(jax.tree.leaves(params[k]), jax.tree.leaves(trained[k])):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert all(jax.tree.leaves(trainable['selector']))
  assert not any(v for k in trained for v in jax.tree.leaves(trainable[k]))

  batch = _fixed_batch(c, model_cfg)
  c.optim.total_steps = 100   # tiny()'s schedule decays to 0 after its 4 steps
  tx = optim.make_optimizer(c.optim, trainable)
  st = state_lib.make_train_state(jax.tree.map(jnp.copy, params), tx, 0)
  update = state_lib.make_update_fn(stages.make_loss('select', models, c), tx, 0.0)
  first = None
  for _ in range(80):
    st, m = update(st, batch)
    first = float(m["loss"]) if first is None else first
  assert float(m['loss']) < 0.2 * first
  assert float(m['exact']) > 0.5, m
  for k in trained:   # S, D and E untouched: the selector is a head on them
    for x, y in zip(jax.tree.leaves(st.params[k]), jax.tree.leaves(trained[k])):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # What the closed loop decodes is what the loss scored.
  from cotdiff_jax.models import Prompt
  tok, ref, mask = models.select_subprompt(st.params, batch['x0'], batch['xi'], Prompt.from_batch(batch))
  right = np.all((np.asarray(tok) == np.where(batch['sub_mask'], batch['sub_tokens'], 0))
                 & (np.asarray(ref) == np.where(batch['sub_tokens'] == prompts.IMG, batch['sub_img_ref'], -1)),
                 axis=-1)
  assert right.mean() > 0.5, right
  # The closed loop's fast path, x_0, the prompt and the bank encoded once per episode, gives the same.
  pr = Prompt.from_batch(batch)
  ctx = models.selector_context(st.params, batch['x0'], pr)
  want = models.select_logits(st.params, batch['x0'], batch['xi'], pr)
  got = models.select_logits(st.params, batch['x0'], batch['xi'], pr, ctx)
  for k in ('tokens', 'ref'):
    np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-5, atol=1e-5)


def test_select_subprompt_refuses_a_planner_without_a_selector():
  from cotdiff_jax import eval as evallib
  from experiments.configs import eval as eval_configs
  c = eval_configs.get_config('tiny')
  c.method = 'select_subprompt'
  c.workdir = '/nonexistent'
  with pytest.raises(ValueError, match="no planner checkpoint or release in workdir '/nonexistent'"):
    evallib.load_everything(c, ('planner', 'policy'))
  c.workdir = 'releases/cpu_tiny'   # a CoTDiffusion planner: trained, but without a step selector
  with pytest.raises(ValueError, match='releases/cpu_tiny/diffusion has none'):
    evallib.load_everything(c, ('planner', 'policy'))


def test_a_config_saved_before_the_selector_reads_as_one_without_it():
  old = {'unet': {'base': 8}, 'prompt': {'depth': 1}}   # no selector section, no newer unet keys
  filled = models_lib.fill_absent(old)
  assert filled['selector'] == {'depth': 0, 'length': 8}
  assert filled['unet']['scene_concat'] is False and filled['unet']['base'] == 8
  assert 'policy' not in filled and 'selector' not in old   # only whole-added sections appear; no aliasing
  assert models_lib.model_option(old, 'selector.depth') == 0
