"""The step selector (nn/selector.py): decoding, its loss, the 'select' stage that grows it onto trained
weights and trains it alone, and evaluation's refusal of a planner without one (CPU, tiny)."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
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


def _episode_subprompts(length=8):
  """One episode's sub-prompts [1, 4, Ls]: put 1 into 4, put 2 into 4, rotate 3, then an invalid step
  worded like the first two (padding)."""
  rot = prompts.build('rotate {obj} by {word:angle} degrees .', length, images=dict(obj=3),
                      words=dict(angle=prompts.word_ids(['90'])[0]))
  steps = [_subprompt(1, 4, length), _subprompt(2, 4, length), tuple(np.asarray(x) for x in rot),
           _subprompt(3, 4, length)]
  return tuple(jnp.asarray(np.stack([s[k] for s in steps])[None]) for k in range(3)), jnp.array(
      [[True, True, True, False]])


def test_allowed_first_objects_are_later_steps_worded_the_same_in_order_free_tasks_only():
  (tokens, img_ref, mask), valid = _episode_subprompts()
  def allowed(step, free):
    out = selector.allowed_first_objects(tokens, img_ref, mask, valid, jnp.array([step]),
                                         jnp.array([free]), 6)
    return np.flatnonzero(np.asarray(out[0])).tolist()
  # Step 0: the object of step 1 is as good (same words, same base); not the rotated one (other words),
  # not the invalid step's.
  assert allowed(0, True) == [1, 2] and allowed(1, True) == [2] and allowed(2, True) == [3]
  assert [allowed(k, False) for k in range(3)] == [[1], [2], [3]]
  # A step without an image token allows nothing.
  t = jnp.where(tokens == selector.IMG, 5, tokens)
  assert not np.asarray(selector.allowed_first_objects(t, img_ref, mask, valid, jnp.array([0]),
                                                      jnp.array([True]), 6)).any()
  from envs.tabletop.tasks import registry
  free = {t: registry.get_task(t, 'L1').order_free for t in registry.task_names()}
  assert sorted(t for t, f in free.items() if f) == ['same_shape', 'same_texture']
  assert registry.get_task('same_texture', 'L3-combo').order_free


def test_the_set_target_is_the_oracle_s_cross_entropy_when_one_object_is_allowed():
  (tokens, img_ref, mask), _ = _episode_subprompts()
  tokens, img_ref, mask = tokens[:, 0], img_ref[:, 0], mask[:, 0]          # put 1 into 4
  slots = 6
  ref = jax.random.normal(jax.random.key(3), (1, tokens.shape[1], slots))
  logits = {'tokens': 30.0 * jax.nn.one_hot(tokens, 40), 'ref': ref}
  one_hot = jax.nn.one_hot(jnp.array([1]), slots) > 0
  plain, m = selector.selector_loss(logits, tokens, img_ref, mask)
  same, m1 = selector.selector_loss(logits, tokens, img_ref, mask, allowed=one_hot)
  np.testing.assert_allclose(float(same), float(plain), rtol=1e-6)
  assert float(m1['exact_set']) == float(m['exact'])
  # Objects 1 and 2 allowed: the first image token's term is -log(p1 + p2); the base's stays plain.
  both = one_hot.at[0, 2].set(True)
  got, _ = selector.selector_loss(logits, tokens, img_ref, mask, allowed=both)
  is_ref = np.flatnonzero(np.asarray(mask[0] & (tokens[0] == selector.IMG)))
  p = np.asarray(jax.nn.softmax(ref[0], -1), np.float64)
  word = float(jnp.mean(optax.softmax_cross_entropy_with_integer_labels(logits['tokens'], jnp.where(mask, tokens, selector.PAD))))
  want = word + (-np.log(p[is_ref[0], 1] + p[is_ref[0], 2]) - np.log(p[is_ref[1], 4])) / 2
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
  # A head sure of object 2 (the later step's) is right under the set, wrong against the oracle.
  _, sub2_ref, _ = (x[None] for x in _subprompt(2, 4))
  sure = _logits_for(tokens, sub2_ref, 40, slots)
  loss2, m2 = selector.selector_loss(sure, tokens, img_ref, mask, allowed=both)
  assert float(loss2) < 1e-3 and float(m2['exact_set']) == 1.0 and float(m2['exact']) == 0.0


def _fixed_batch(c, model_cfg, slots=4):
  """A synthetic transition batch whose sub-prompt names the bank slots that the bank's images mark: the
  object to move is the white image, its base the grey one, the other slots dark noise; which slots
  those are varies between examples, so only reading the images gets them right."""
  src = source.make_source(c, c.per_device_batch)
  batch = dict(jax.device_get(src.batch(0)))
  b = batch['xi'].shape[0]
  shape = batch['bank_images'].shape
  bank = np.asarray(jax.random.randint(jax.random.key(5), (b, slots) + shape[2:], 0, 60)).astype(np.uint8)
  subs, done = [], np.zeros((b, slots), bool)
  for i in range(b):
    obj, base = 1 + i % (slots - 1), 1 + (i + 1) % (slots - 1)
    bank[i, obj], bank[i, base] = 250, 160
    done[i, base] = True   # the done head's target: also read off the images
    subs.append(_subprompt(obj, base, model_cfg.selector.length))
  batch['bank_images'], batch['bank_mask'], batch['sub_done'] = bank, np.ones((b, slots), bool), done
  batch['sub_memory'] = np.stack([np.zeros_like(done), done], -1)   # as if an earlier step named the base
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
  # The head also reads V's tokens of x_0 and x_i: the selector_context check below covers that path
  # too (StepSelector without them: test_frame_tokens_are_read_and_add_one_parameter).
  c.model.selector.frame_tokens = True
  c.model.selector.done_head = True   # and says which objects are done (test_the_done_loss_...)
  c.model.selector.memory = True      # and reads the batch's sub_memory (test_memory_...)
  c.model.selector.copy_pointer = True   # and may copy the prompt's images (test_a_copy_pointer_...)
  c.model.selector.locate = True         # and finds the bank objects in x_0 and x_i (test_locate_...)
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
  assert float(m["exact"]) > 0.5 and float(m["done_acc"]) > 0.9, m
  for k in trained:   # S, D and E untouched: the selector is a head on them
    for x, y in zip(jax.tree.leaves(st.params[k]), jax.tree.leaves(trained[k])):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # What the closed loop decodes is what the loss scored.
  from cotdiff_jax.models import Prompt
  pr = Prompt.from_batch(batch)
  with pytest.raises(ValueError, match='reads memory'):
    models.select_logits(st.params, batch['x0'], batch['xi'], pr)
  # The closed loop's memory starts empty: with the batch's memory in the context the same sub-prompts.
  ctx = models.selector_context(st.params, batch['x0'], pr)
  assert ctx.memory.shape == batch['sub_memory'].shape and not np.asarray(ctx.memory).any()
  ctx = ctx.replace(memory=jnp.asarray(batch['sub_memory']))
  tok, ref, mask = models.select_subprompt(st.params, batch['x0'], batch['xi'], pr, ctx)
  right = np.all((np.asarray(tok) == np.where(batch['sub_mask'], batch['sub_tokens'], 0))
                 & (np.asarray(ref) == np.where(batch['sub_tokens'] == prompts.IMG, batch['sub_img_ref'], -1)),
                 axis=-1)
  assert right.mean() > 0.5, right
  # The closed loop's fast path, x_0, the prompt and the bank encoded once per episode, gives the same.
  want = models.select_logits(st.params, batch['x0'], batch['xi'], pr, memory=batch['sub_memory'])
  got = models.select_logits(st.params, batch['x0'], batch['xi'], pr, ctx)
  for k in ('tokens', 'ref', 'done'):
    np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-5, atol=1e-5)


def test_frame_tokens_are_read_and_add_one_parameter():
  sel = selector.StepSelector(8, 40, 1, 2)
  b, d = 2, 16
  k = jax.random.split(jax.random.key(0), 4)
  z, p, bank = (jax.random.normal(k[0], (b, 4, d)), jax.random.normal(k[1], (b, 3, d)),
                jax.random.normal(k[2], (b, 5, d)))
  args = (z, p, jnp.ones((b, 3), bool), bank, jnp.ones((b, 5), bool))
  frames = tuple(jax.random.normal(kk, (b, 6, d)) for kk in jax.random.split(k[3]))
  plain = sel.init(jax.random.key(1), *args)
  with_frames = sel.init(jax.random.key(1), *args, frames)
  assert set(with_frames['params']) - set(plain['params']) == {'frame_segment'}
  base = sel.apply(with_frames, *args, frames)
  moved = sel.apply(with_frames, *args, (frames[0], frames[1].at[:, 0].add(1.0)))
  assert not np.allclose(np.asarray(base['ref']), np.asarray(moved['ref']))
  assert base['ref'].shape == (b, 8, 5) and base['tokens'].shape == (b, 8, 40)


def test_memory_is_the_slots_earlier_subprompts_named_and_folds_step_by_step():
  # An episode of three steps (the third invalid) and a second one of one step: put 3 into 1, put 2 into
  # 1, then put 4 into 2 (not taken).
  steps = [[_subprompt(3, 1), _subprompt(2, 1), _subprompt(4, 2)], [_subprompt(2, 4)] * 3]
  tokens, img_ref, mask = (np.stack([np.stack([s[k] for s in ep]) for ep in steps]) for k in range(3))
  valid = np.array([[True, True, False], [True, False, False]])
  kb = 6
  want = np.zeros((2, kb, 2), bool)
  for step in range(4):
    got = np.asarray(selector.memory_before(tokens, img_ref, mask, valid, np.full(2, step, np.int32), kb))
    np.testing.assert_array_equal(got, want, err_msg=f'step {step}')
    if step < 3:   # the closed loop's fold: after a step, what its sub-prompt named counts as named
      named = np.asarray(selector.subprompt_slots(tokens[:, step], img_ref[:, step], mask[:, step], kb))
      want = want | (named & valid[:, step, None, None])
  assert want[0, [3, 2], 0].all() and want[0, 1, 1] and want[0].sum() == 3   # 4 and 2 of step 3 not in
  assert want[1, 2, 0] and want[1, 4, 1] and want[1].sum() == 2
  sel = selector.StepSelector(8, 40, 1, 2, memory=True)
  args = (jnp.ones((2, 4, 16)), jnp.ones((2, 3, 16)), jnp.ones((2, 3), bool),
          jax.random.normal(jax.random.key(2), (2, kb, 16)), jnp.ones((2, kb), bool))
  with pytest.raises(ValueError, match='reads memory'):
    sel.init(jax.random.key(0), *args)
  variables = sel.init(jax.random.key(0), *args, memory=jnp.zeros((2, kb, 2), bool))
  assert set(variables['params']) - set(selector.StepSelector(8, 40, 1, 2).init(
      jax.random.key(0), *args)['params']) == {'memory_embed'}
  empty = sel.apply(variables, *args, memory=jnp.zeros((2, kb, 2), bool))
  full = sel.apply(variables, *args, memory=jnp.asarray(want))
  assert not np.allclose(np.asarray(empty['ref']), np.asarray(full['ref']))


def test_the_done_loss_scores_object_slots_only_and_its_recall_counts_done_ones():
  bank_mask = np.array([[True, True, True, True, False]])
  done = np.array([[False, True, False, False, False]])
  right = jnp.asarray(np.where(done, 20.0, -20.0))
  loss, m = selector.done_loss(right, done, bank_mask)
  assert float(loss) < 1e-6 and float(m['done_acc']) == 1.0 and float(m['done_recall']) == 1.0
  # 'Never done' is right on two of the three object slots and finds none of the done ones; the goal
  # scene's slot 0 and the empty slot 4 do not count, whatever they say.
  never = jnp.asarray(np.array([[20.0, -20.0, -20.0, -20.0, 20.0]]))
  loss, m = selector.done_loss(never, done, bank_mask)
  assert float(m['done_acc']) == pytest.approx(2 / 3) and float(m['done_recall']) == 0.0
  assert float(loss) == pytest.approx(20.0 / 3, rel=1e-4)
  # Balanced: the one done slot (loss 20) weighs as much as the two others (about 0) together.
  loss, _ = selector.done_loss(never, done, bank_mask, balance=True)
  assert float(loss) == pytest.approx(10.0, rel=1e-4)
  sel = selector.StepSelector(8, 40, 1, 2, done_head=True)
  args = (jnp.ones((1, 4, 16)), jnp.ones((1, 3, 16)), jnp.ones((1, 3), bool), jnp.ones((1, 5, 16)),
          jnp.asarray(bank_mask))
  variables = sel.init(jax.random.key(0), *args)
  out = sel.apply(variables, *args)
  assert out['done'].shape == (1, 5) and out['done'].dtype == jnp.float32
  # The pointer reads the done probability through a per-position coefficient that starts at zero.
  assert not np.any(np.asarray(variables['params']['done_weight']['kernel']))
  lifted = jax.tree.map(lambda x: x, variables)
  lifted['params']['done_weight']['bias'] = jnp.ones_like(lifted['params']['done_weight']['bias'])
  moved = sel.apply(lifted, *args)
  step = np.asarray(moved['ref'] - out['ref'])[0, :, :4]   # the empty slot 4 stays at NEG
  np.testing.assert_allclose(step, np.broadcast_to(np.asarray(jax.nn.sigmoid(out['done']))[0, :4], step.shape),
                             rtol=1e-5, atol=1e-5)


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
  assert filled['selector'] == {'depth': 0, 'length': 8, 'frame_tokens': False, 'done_head': False,
                                'memory': False, 'copy_pointer': False, 'locate': False}
  assert filled['unet']['scene_concat'] is False and filled['unet']['base'] == 8
  assert 'policy' not in filled and 'selector' not in old   # only whole-added sections appear; no aliasing
  assert models_lib.model_option(old, 'selector.depth') == 0


def _copy_reference(ref, copy, prompt_ref, prompt_mask, bank_mask, gate):
  """mix_copy_pointer written out with loops and floats, for one batch row at a time."""
  b, ls, kb = ref.shape
  out = np.zeros((b, ls, kb))
  for i in range(b):
    valid = [j for j in range(prompt_ref.shape[1])
             if prompt_mask[i, j] and prompt_ref[i, j] >= 0 and bank_mask[i, prompt_ref[i, j]]]
    for l in range(ls):
      p_ptr = np.where(bank_mask[i], np.exp(ref[i, l] - ref[i, l][bank_mask[i]].max()), 0.0)
      p_ptr /= p_ptr.sum()
      if not valid:
        p = p_ptr
      else:
        w = np.exp(copy[i, l, valid] - copy[i, l, valid].max())
        p_copy = np.zeros(kb)
        for j, wj in zip(valid, w / w.sum()):
          p_copy[prompt_ref[i, j]] += wj
        g = 1.0 / (1.0 + np.exp(-gate[i, l]))
        p = g * p_copy + (1 - g) * p_ptr
      out[i, l] = np.log(np.maximum(p, 1e-300))
  return out


def test_the_copy_pointer_mixes_prompt_images_by_their_bank_slots_as_a_loop_does():
  rng = np.random.default_rng(0)
  b, ls, lp, kb = 3, 4, 6, 5
  ref, copy, gate = rng.normal(size=(b, ls, kb)), rng.normal(size=(b, ls, lp)), rng.normal(size=(b, ls))
  # Row 0: two positions show slot 2 (their mass adds up), one shows slot 4; row 1: an image whose slot
  # holds no image (bank_mask False) and a padded one, which cannot be copied; row 2: no image at all.
  prompt_ref = np.array([[-1, 2, -1, 2, 4, -1], [1, -1, 3, -1, 2, -1], [-1] * 6])
  prompt_mask = np.array([[1, 1, 1, 1, 1, 0], [1, 1, 1, 1, 0, 0], [1] * 6], bool)
  bank_mask = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 0, 1], [1, 1, 1, 1, 0]], bool)
  got = np.asarray(selector.mix_copy_pointer(*(jnp.asarray(a) for a in (ref, copy, prompt_ref, prompt_mask,
                                                                          bank_mask, gate))))
  want = _copy_reference(ref, copy, prompt_ref, prompt_mask, bank_mask, gate)
  use = np.broadcast_to(bank_mask[:, None, :], got.shape)
  np.testing.assert_allclose(got[use], want[use], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.exp(got).sum(-1), 1.0, atol=1e-5)   # a distribution over the bank's slots


def test_a_copy_pointer_selector_names_the_prompt_image_its_gate_and_attention_choose():
  sel = selector.StepSelector(8, 40, 1, 2, copy_pointer=True)
  b, d, kb = 2, 16, 6
  k = jax.random.split(jax.random.key(0), 3)
  z, p, bank = (jax.random.normal(k[0], (b, 4, d)), jax.random.normal(k[1], (b, 5, d)),
                jax.random.normal(k[2], (b, kb, d)))
  args = (z, p, jnp.ones((b, 5), bool), bank, jnp.ones((b, kb), bool))
  with pytest.raises(ValueError, match='copies prompt images'):
    sel.init(jax.random.key(1), *args)
  prompt_ref = jnp.array([[-1, 3, -1, 5, -1], [4, -1, -1, -1, 2]])
  variables = sel.init(jax.random.key(1), *args, prompt_ref=prompt_ref)
  assert set(variables['params']) - set(selector.StepSelector(8, 40, 1, 2).init(
      jax.random.key(1), *args)['params']) == {'copy_query', 'copy_key', 'copy_gate'}
  # Gate open: every position names a slot that one of the prompt's images shows, whatever the pointer
  # says. Gate shut: the pointer alone, as a selector without the copy (same parameters otherwise).
  def with_gate(bias):
    params = dict(variables['params'], copy_gate={**variables['params']['copy_gate'],
                                                  'bias': jnp.full((1,), bias)})
    return np.asarray(sel.apply({'params': params}, *args, prompt_ref=prompt_ref)['ref'])
  opened, shut = with_gate(50.0), with_gate(-50.0)
  assert set(np.unique(opened.argmax(-1)[0])) <= {3, 5} and set(np.unique(opened.argmax(-1)[1])) <= {2, 4}
  plain = {k: v for k, v in variables['params'].items() if not k.startswith('copy_')}
  pointer = selector.StepSelector(8, 40, 1, 2).apply({'params': plain}, *args)['ref']
  np.testing.assert_allclose(shut, np.asarray(jax.nn.log_softmax(pointer, -1)), atol=1e-4)
  for got in (opened, shut):
    np.testing.assert_allclose(np.exp(got).sum(-1), 1.0, atol=1e-4)


def test_soft_locations_find_the_patch_a_query_matches_in_each_view():
  grid = (2, 3, 4)
  nv, h, w = grid
  d = 8
  keys = np.zeros((1, nv * h * w, d), np.float32)
  keys[0, 0 * h * w + 1 * w + 2, 0] = 1.0    # view 0: patch (1, 2)
  keys[0, 1 * h * w + 2 * w + 0, 0] = 1.0    # view 1: patch (2, 0)
  query = np.zeros((1, 2, d), np.float32)
  query[0, 0, 0] = 200.0                     # slot 0 looks for that feature; slot 1 for nothing
  got = np.asarray(selector.soft_locations(jnp.asarray(query), jnp.asarray(keys), grid))
  centres = np.asarray(selector.patch_centres(h, w)).reshape(h, w, 2)
  np.testing.assert_allclose(got[0, 0, 0, :2], centres[1, 2], atol=1e-4)
  np.testing.assert_allclose(got[0, 0, 1, :2], centres[2, 0], atol=1e-4)
  np.testing.assert_allclose(got[0, 0, :, 2], 1.0, atol=1e-4)              # all of the attention on it
  np.testing.assert_allclose(got[0, 1, :, :2], 0.0, atol=1e-5)             # uniform: the grid's centre
  np.testing.assert_allclose(got[0, 1, :, 2], 1.0 / (h * w), atol=1e-6)
  np.testing.assert_allclose(centres[0, 0], [-1 + 1 / h, -1 + 1 / w], rtol=1e-6)


def test_locate_starts_as_the_selector_without_it_and_then_reads_where_things_stand():
  grid = (1, 2, 3)
  b, d, kb = 2, 16, 5
  k = jax.random.split(jax.random.key(0), 5)
  z, p, bank = (jax.random.normal(k[0], (b, 4, d)), jax.random.normal(k[1], (b, 3, d)),
                jax.random.normal(k[2], (b, kb, d)))
  args = (z, p, jnp.ones((b, 3), bool), bank, jnp.ones((b, kb), bool))
  # large patch tokens, so that each bank token's attention over them is peaked
  frames = (30.0 * jax.random.normal(k[3], (b, 6, d)), 30.0 * jax.random.normal(k[4], (b, 6, d)))
  sel = selector.StepSelector(8, 40, 1, 2, locate=True, frame_grid=grid)
  with pytest.raises(ValueError, match='finds the bank objects'):
    sel.init(jax.random.key(1), *args)
  variables = sel.init(jax.random.key(1), *args, locate_frames=frames)
  plain_sel = selector.StepSelector(8, 40, 1, 2)
  plain = {n: v for n, v in variables['params'].items() if not n.startswith('locate_')}
  assert set(variables['params']) - set(plain) == {'locate_query', 'locate_key', 'locate_embed'}
  want = plain_sel.apply({'params': plain}, *args)
  got = sel.apply(variables, *args, locate_frames=frames)
  for n in ('tokens', 'ref'):
    np.testing.assert_allclose(np.asarray(got[n]), np.asarray(want[n]), atol=1e-5)
  # Once its embedding has learned anything, a frame whose contents moved changes the choice.
  kern = variables['params']['locate_embed']['kernel']
  params = dict(variables['params'], locate_embed={'kernel': jax.random.normal(jax.random.key(9), kern.shape),
                                                   'bias': variables['params']['locate_embed']['bias']})
  a = sel.apply({'params': params}, *args, locate_frames=frames)
  moved = sel.apply({'params': params}, *args, locate_frames=(jnp.roll(frames[0], 2, axis=1), frames[1]))
  assert not np.allclose(np.asarray(a['ref']), np.asarray(moved['ref']), atol=1e-4)


def test_a_select_run_from_a_selector_release_keeps_its_head_or_starts_a_new_one_when_built_otherwise(tmp_path):
  """init_from a released selector: the same selector switches continue its head; other switches (here
  the copy pointer) get a fresh head on its other weights, and the run's notes say so."""
  base = tiny(tmp_path / 'a')
  _, old = T.pipeline_stage(base, 'select')
  old.model.selector.memory = True
  cfg_old = T.resolve(old)
  shapes = jax.eval_shape(lambda: stages.init_params(models_lib.make_models(cfg_old), jax.random.key(3), 'select'))
  leaves, tree = jax.tree.flatten(shapes)
  rng = np.random.default_rng(1)
  trained = tree.unflatten([rng.normal(0.0, 0.1, l.shape).astype(l.dtype) for l in leaves])
  _fake_ckpt(tmp_path / 'ck', 'select', old, trained)
  release.export(str(tmp_path / 'ck'), str(tmp_path / 'rel'), dtype='float32')

  def start(copy_pointer):
    _, c = T.pipeline_stage(tiny(tmp_path / f'b{copy_pointer}'), 'select')
    c.model.selector.memory, c.model.selector.copy_pointer = True, copy_pointer
    c.init_from = str(tmp_path / 'rel')
    cfg = T.resolve(c)
    models = models_lib.make_models(cfg)
    return loop.init_stage_params(c, 'select', models, cfg, loop.stage_meta(c, 'select', cfg, c.per_device_batch))

  same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y))
                          for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  params, _, notes = start(False)
  assert same(params, trained) and 'init_from_selector_replaced' not in notes
  params, trainable, notes = start(True)
  assert notes['init_from_selector_replaced']['copy_pointer'] is False
  assert {'copy_query', 'copy_key', 'copy_gate'} <= set(params['selector'])
  assert not same(params['selector']['queries'], trained['selector']['queries'])
  assert all(same(params[k], trained[k]) for k in trained if k != 'selector')
  assert all(jax.tree.leaves(trainable['selector']))
