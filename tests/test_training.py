"""Training stages, loop, resume, stage-1 compatibility, config validation and export (CPU, tiny)."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cotdiff_jax import models as models_lib
from cotdiff_jax.train import checkpoint, loop, optim, release, source, stages, state as state_lib
from experiments.configs import train as T


def tiny(workdir='/tmp/unused'):
  c = T.get_config('tiny')
  c.workdir = str(workdir)
  m = c.model
  m.token_width = 16
  m.heads = 2
  m.mask_head.hidden = 16
  m.unet.update(base=8, mults=(1, 2), attn_levels=(1,), heads=2)
  m.diffusion.update(num_steps=20, sample_steps=2)
  m.policy.update(conv_widths=(8, 8, 8), conv_out=4, hidden=16, bins_x=8, bins_y=8, bins_yaw=8)
  c.steps = 4
  c.per_device_batch = 4
  c.optim.lr = 3e-3
  c.optim.warmup_steps = 0
  c.ckpt.every = 2
  c.log_every = 2
  c.data.source = 'synthetic'
  c.data.episodes_per_refresh = 4
  c.data.refresh_every = 0
  c.diffusion.grid_every = 0
  c.diffusion.stage1_ckpt = ''
  return c


def _losses_of_a_few_steps(stage, c, models, params, batch, steps=6):
  loss_fn = stages.make_loss(stage, models, c)
  tx = optim.make_optimizer(c.optim, stages.trainable_mask(stage, params))
  st = state_lib.make_train_state(jax.tree.map(jnp.copy, params), tx, 0)   # the update donates its state
  # A fixed rng so the diffusion loss sees the same noise every step: the drop is from learning only.
  fixed = lambda p, b, rng: loss_fn(p, b, jax.random.key(1))
  update = state_lib.make_update_fn(fixed, tx, 0.9)
  losses = []
  for _ in range(steps):
    st, m = update(st, batch)
    losses.append(float(m['loss']))
  return losses


@pytest.mark.parametrize('trees', [('align', 'diffusion'), ('policy',)], ids=['planner', 'policy'])
def test_a_few_steps_lower_the_loss_on_a_fixed_batch(trees):
  """Stages 1 and 2 train the same planner tree: one init (a ~40 s compile on CI's CPU) serves both."""
  c = tiny()
  for stage in trees:
    T.validate(c, stage)
  models = models_lib.make_models(T.resolve(c))
  params = stages.init_params(models, jax.random.key(0), trees[0])
  batch = source.SyntheticSource(c.env, 4, 0, 0, 8).batch(0)
  for stage in trees:
    losses = _losses_of_a_few_steps(stage, c, models, params, batch)
    assert all(np.isfinite(losses)), (stage, losses)
    assert losses[-1] < losses[0], (stage, losses)


def test_stage2_mask_term_is_stage1s_whole_loss(monkeypatch):
  """With S fine-tuned, stage 2 adds mask_weight x stage 1's loss (BCE and dice, stage 1's weights) on
  the same z_align. Stand-in models: only the plumbing is under test, and a real planner costs a
  minute of CPU here."""
  from types import SimpleNamespace as NS
  rng = np.random.default_rng(0)
  params = {'z': jnp.asarray(rng.normal(size=(2, 2, 2, 4)), jnp.float32)}
  batch = {'x0': None, 'xi': jnp.zeros((2, 1)), 'xnext': None,
           'change_mask': jnp.asarray(rng.random((2, 2, 4, 8)) < 0.3)}
  models = NS(cfg=NS(vision=NS(patch=2)), schedule=NS(num_steps=10),
              condition=lambda p, x0, xi, prompt: NS(z_align=p['z']),
              align_apply=lambda p, x0, xi, prompt: p['z'], mask_logits=lambda p, z: 3.0 * z)
  monkeypatch.setattr(stages, 'Prompt', NS(from_batch=lambda b: None))
  monkeypatch.setattr(stages.losses, 'eq2_term', lambda *a: jnp.float32(0.25))
  c = tiny()
  c.diffusion.update(freeze_align=False, mask_weight=0.5)
  c.align.update(bce_weight=0.3, dice_weight=2.0)
  T.validate(c)
  loss, aux = stages.make_loss('diffusion', models, c)(params, batch, jax.random.key(0))
  align, m = stages.make_loss('align', models, c)(params, batch, None)
  assert float(m['mask_dice']) > 0 and float(aux['mask_dice']) == float(m['mask_dice'])
  np.testing.assert_allclose(float(loss), 0.25 + 0.25 + 0.5 * float(align), rtol=1e-6)


@pytest.mark.parametrize('grid', [(), (2, 4)])
def test_stage1_trains_only_s_and_d(grid):
  c = tiny()
  c.model.prompt.image_grid = grid
  models = models_lib.make_models(T.resolve(c))
  # Masks depend only on the tree's structure: shapes suffice (a real init compiles for ~26 s).
  params = jax.eval_shape(lambda: models.init(jax.random.key(0), trees=('planner',)))['planner']
  assert ('image_grid' in params) == bool(grid)
  mask = stages.trainable_mask('align', params)
  assert all(jax.tree.leaves(mask['align'])) and not any(jax.tree.leaves(mask['unet']))
  frozen2 = stages.trainable_mask('diffusion', params, freeze_align=True)
  assert not any(jax.tree.leaves(frozen2['vision'])) and all(jax.tree.leaves(frozen2['unet']))
  if grid:  # the prompt's grid tokens belong to S: trained in stage 1, carried into stage 2
    assert all(jax.tree.leaves(mask['image_grid'])) and not any(jax.tree.leaves(frozen2['image_grid']))
  fresh = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), params)
  stage1 = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), params)
  loaded = stages.load_align(fresh, stage1)
  for part in stages.ALIGN_PARTS:
    if part in params:
      assert all(bool(jnp.all(x == 1)) for x in jax.tree.leaves(loaded[part])), part
  assert all(bool(jnp.all(x == 0)) for x in jax.tree.leaves(loaded['unet']))


def test_resume_equals_no_interruption(tmp_path):
  a = tiny(tmp_path / 'a')
  full = loop.run_stage(a, 'policy', progress=False)
  b = tiny(tmp_path / 'b')
  loop.run_stage(b, 'policy', progress=False, stop_at=3)     # crash after step 3: last save at 2
  with pytest.raises(FileExistsError, match='--resume'):
    loop.run_stage(b, 'policy', progress=False)
  resumed = loop.run_stage(b, 'policy', progress=False, resume=True)
  assert resumed.step == full.step == 4
  for x, y in zip(jax.tree.leaves(full.state.params), jax.tree.leaves(resumed.state.params)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
  for x, y in zip(jax.tree.leaves(full.state.ema_params), jax.tree.leaves(resumed.state.ema_params)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
  lines = [json.loads(l) for l in open(os.path.join(resumed.log_dir, 'metrics.jsonl'))]
  assert [l['step'] for l in lines] == [2, 4]
  assert '4' in resumed.summary and 'checkpoint' in resumed.summary


def _fake_ckpt(directory, stage, c, params):
  mgr = checkpoint.open_manager(str(directory), keep=1, every=1)
  st = state_lib.make_train_state(params, optax.sgd(0.1), 0)
  meta = loop.stage_meta(c, stage, T.resolve(c), 4, command='test')
  checkpoint.save(mgr, 1, st, meta, force=True)
  mgr.wait_until_finished()
  mgr.close()


def test_stage2_refuses_incompatible_stage1_checkpoint(tmp_path):
  other = tiny(tmp_path)
  other.model.token_width = 32
  _fake_ckpt(tmp_path / 'align' / 'ckpt', 'align', other, {'w': jnp.ones((2,))})
  c = tiny(tmp_path)
  c.diffusion.stage1_ckpt = 'auto'
  models = models_lib.make_models(T.resolve(c))
  meta = loop.stage_meta(c, 'diffusion', T.resolve(c), 4)
  with pytest.raises(ValueError, match='model_config.token_width: 32 != 16'):
    loop.init_stage_params(c, 'diffusion', models, T.resolve(c), meta)


def test_a_named_stage1_checkpoint_replaces_the_released_s_under_init_from(tmp_path, monkeypatch):
  """init_from continues E; diffusion.stage1_ckpt, when it names a path, puts a new S (and D) under it.
  Filled trees of the planner's shapes stand in for an init and a release (a real init compiles)."""
  c = tiny(tmp_path)
  models = models_lib.make_models(T.resolve(c))
  shapes = jax.eval_shape(lambda: models.init(jax.random.key(0), trees=('planner',)))['planner']
  fill = lambda v: jax.tree.map(lambda s: jnp.full(s.shape, v, s.dtype), shapes)
  _fake_ckpt(tmp_path / 's1', 'align', c, fill(1.0))
  monkeypatch.setattr(stages, 'init_params', lambda *a: fill(0.0))
  monkeypatch.setattr(loop, 'load_init_from', lambda c, p, meta: (fill(2.0), {'steps_before': 7}))
  c.init_from = str(tmp_path / 'release')
  meta = loop.stage_meta(c, 'diffusion', T.resolve(c), 4)
  values = lambda tree: {float(v) for x in jax.tree.leaves(tree) for v in np.unique(np.asarray(x))}
  params, _, notes = loop.init_stage_params(c, 'diffusion', models, T.resolve(c), meta)
  assert values(params) == {2.0} and 'stage1_ckpt' not in notes   # '' (tiny's): the release's S
  c.diffusion.stage1_ckpt = str(tmp_path / 's1')
  params, mask, notes = loop.init_stage_params(c, 'diffusion', models, T.resolve(c), meta)
  for part in stages.ALIGN_PARTS:
    if part in params:
      assert values(params[part]) == {1.0}, part
      assert not any(jax.tree.leaves(mask[part])), part   # freeze_align (the default) still holds
  assert values(params['unet']) == {2.0} and all(jax.tree.leaves(mask['unet']))
  assert notes['stage1_over_init_from'] and notes['stage1_step'] == 1 and notes['steps_before'] == 7


@pytest.mark.parametrize('field, value, match', [
    ('steps', 0, 'steps=0'),
    ('per_device_batch', 0, 'per_device_batch'),
    ('policy.head', 'susie', 'policy.head'),
    ('data.tasks', ('nope',), 'data.tasks'),
    ('diffusion.ema_decay', 1.0, r'diffusion.ema_decay=1.0 is invalid; allowed: \[0, 1\)'),
    ('model.height', 64, 'model.height=64 .*env.height=32'),
    ('model.abstract.width', 17, r'abstract.width=17 is invalid; allowed: 0 \(= token_width\) or \[16, 1024\] divisible by heads'),
    ('policy.imagined', 1.5, r'policy.imagined=1.5 is invalid; allowed: \[0, 1\]'),
    ('policy.imagined', 0.5, "policy.imagined=0.5 .*unless data.dirs are datasets"),
])
def test_config_validation_names_the_field(field, value, match):
  c = tiny()
  node = c
  *parents, leaf = field.split('.')
  for p in parents:
    node = node[p]
  node[leaf] = value
  with pytest.raises(ValueError, match=match):
    T.validate(c)


def test_imagined_subgoals_need_datasets_that_hold_them(tmp_path):
  from envs import dataset
  from envs.tabletop import config as envcfg
  plain = tmp_path / 'plain'
  plain.mkdir()
  meta = dataset.make_meta(envcfg.env_config('rearrange', 'L1'), 'train', 0, 1, 1)
  dataset.write_json(str(plain / dataset.META), dict(meta, fields={'frames': {'dtype': 'uint8', 'shape': [1]}}))
  c = tiny(tmp_path)
  c.data.dirs = (str(plain),)
  c.policy.imagined = 0.5
  # Dirs that the run would not read (the tiny test config's synthetic source) hold no subgoals either.
  with pytest.raises(ValueError, match='policy.imagined=0.5 .*unless data.dirs are datasets'):
    T.validate(c)
  c.data.source = 'dataset'
  with pytest.raises(ValueError, match=f'policy.imagined=0.5 .*without planner_subgoals \\({plain}'):
    T.validate(c)
  c.policy.head = 'abstract'
  with pytest.raises(ValueError, match="unless policy.head is 'policy'"):
    T.validate(c)
  c.policy.imagined = 0.0
  T.validate(c)


def test_both_eq2_terms_off_is_refused():
  c = tiny()
  c.diffusion.forward = c.diffusion.backward = False
  with pytest.raises(ValueError, match='diffusion.forward'):
    T.validate(c)


def test_presets_validate():
  for p in T.PRESETS:
    T.validate(T.get_config(p))


@pytest.mark.parametrize('dtype', ['bfloat16', 'float32'])
def test_export_round_trip(tmp_path, dtype):
  c = tiny(tmp_path)
  params = {'a': {'k': jnp.linspace(-2, 2, 12).reshape(3, 4)}, 'b': jnp.arange(3, dtype=jnp.int32)}
  _fake_ckpt(tmp_path / 'ck', 'diffusion', c, params)
  m = release.export(str(tmp_path / 'ck'), str(tmp_path / 'rel'), dtype=dtype)
  got, m2 = release.load_release(str(tmp_path / 'rel'))
  assert m == m2 and m['steps'] == 1 and m['stage'] == 'diffusion' and m['env_hash']
  assert m['config']['steps'] == c.steps and m['command'] == 'test'
  tol = 1e-2 if dtype == 'bfloat16' else 0
  np.testing.assert_allclose(got['a']['k'], np.asarray(params['a']['k']), atol=tol)
  np.testing.assert_array_equal(got['b'], np.arange(3))
  with open(tmp_path / 'rel' / 'params.npz', 'ab') as f:
    f.write(b'x')
  with pytest.raises(ValueError, match='sha256'):
    release.load_release(str(tmp_path / 'rel'))


def test_deadline_saves_stops_and_resume_finishes_exactly(tmp_path):
  full = loop.run_stage(tiny(tmp_path / 'a'), 'policy', progress=False)
  b = tiny(tmp_path / 'b')
  cut = loop.run_stage(b, 'policy', progress=False, deadline=0.0)    # long past: stop after step 1
  assert not cut.finished and cut.step == 1
  assert checkpoint.latest_step(cut.ckpt_dir) == 1
  resumed = loop.run_stage(b, 'policy', progress=False, resume=True)
  assert resumed.finished and resumed.step == full.step == 4
  for x, y in zip(jax.tree.leaves(full.state.params), jax.tree.leaves(resumed.state.params)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


def test_release_dir_loads_like_its_checkpoint(tmp_path):
  from cotdiff_jax import eval as evallib
  c = tiny(tmp_path)
  params = {'a': {'k': jnp.linspace(-1, 1, 6).reshape(2, 3)}}
  _fake_ckpt(tmp_path / 'ck', 'policy', c, params)
  release.export(str(tmp_path / 'ck'), str(tmp_path / 'rel'), dtype='float32')
  p_ck, m_ck = evallib.load_weights(str(tmp_path / 'ck'))
  p_rel, m_rel = evallib.load_weights(str(tmp_path / 'rel'))
  np.testing.assert_array_equal(p_ck['a']['k'], p_rel['a']['k'])
  for k in ('stage', 'step', 'model_config', 'env_config', 'policy_head', 'env_config_hash'):
    assert m_rel[k] == m_ck[k], k


def test_init_from_a_release_continues_its_weights_and_counts_its_steps(tmp_path):
  from cotdiff_jax import eval as evallib
  first = loop.run_stage(tiny(tmp_path / 'a'), 'policy', progress=False)
  release.export(first.ckpt_dir, str(tmp_path / 'rel'), dtype='float32')
  c = tiny(tmp_path / 'b')
  c.init_from = str(tmp_path / 'rel')
  c.data.seed = 1
  model_cfg = T.resolve(c)
  models = models_lib.make_models(model_cfg)
  meta = loop.stage_meta(c, 'policy', model_cfg, c.per_device_batch)
  params, _, notes = loop.init_stage_params(c, 'policy', models, model_cfg, meta)
  for x, y in zip(jax.tree.leaves(params), jax.tree.leaves(first.state.ema_params)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert notes['steps_before'] == 4 and notes['init_from_step'] == 4
  second = loop.run_stage(c, 'policy', progress=False)
  assert second.step == 4
  release.export(second.ckpt_dir, str(tmp_path / 'rel2'), dtype='float32')
  _, meta2 = evallib.load_weights(str(tmp_path / 'rel2'))
  prov = evallib._provenance({}, str(tmp_path / 'rel2'), meta2)
  assert prov['steps_before'] == 4 and prov['total_steps'] == 8
  assert prov['examples_seen'] == 8 * c.per_device_batch
  # Counted in examples: a continued run at another batch adds its own, not its batch times all steps.
  e = tiny(tmp_path / 'e2')
  e.init_from, e.data.seed, e.per_device_batch = str(tmp_path / 'rel2'), 2, 2 * c.per_device_batch
  third = loop.run_stage(e, 'policy', progress=False)
  release.export(third.ckpt_dir, str(tmp_path / 'rel3'), dtype='float32')
  _, meta3 = evallib.load_weights(str(tmp_path / 'rel3'))
  prov = evallib._provenance({}, str(tmp_path / 'rel3'), meta3)
  assert meta3['examples_before'] == 8 * c.per_device_batch and prov['total_steps'] == 12
  assert prov['examples_seen'] == 8 * c.per_device_batch + 4 * e.per_device_batch
  del meta3['examples_before']  # a continued run from before the count was recorded
  assert evallib._provenance({}, str(tmp_path / 'rel3'), meta3)['examples_seen'] is None
  # Weights trained on an older benchmark version continue (and say so); another env config is refused.
  manifest_path = tmp_path / 'rel' / release.MANIFEST
  manifest = json.loads(manifest_path.read_text())
  manifest['env_config']['version'] = '0.2.0'
  manifest_path.write_text(json.dumps(manifest))
  _, _, notes = loop.init_stage_params(c, 'policy', models, model_cfg, meta)
  assert notes['init_from_benchmark_version'] == '0.2.0'
  # A spatula-frame release in another compute dtype continues with block-frame push targets (and says so).
  manifest['model_config']['policy'].pop('push_target')
  manifest['model_config']['dtype'] = 'bfloat16' if model_cfg.dtype != 'bfloat16' else 'float32'
  manifest_path.write_text(json.dumps(manifest))
  assert models.push_target('policy') == 'block'
  _, _, notes = loop.init_stage_params(c, 'policy', models, model_cfg, meta)
  assert notes['init_from_push_target'] == 'spatula'
  # Weights saved before a model switch existed continue under a config that has it off.
  del manifest['model_config']['unet']['attn_pos'], manifest['model_config']['unet']['scene_concat']
  manifest_path.write_text(json.dumps(manifest))
  loop.init_stage_params(c, 'policy', models, model_cfg, meta)
  manifest['env_config']['placement_tries'] += 1
  manifest_path.write_text(json.dumps(manifest))
  with pytest.raises(ValueError, match='env_config.placement_tries'):
    loop.init_stage_params(c, 'policy', models, model_cfg, meta)
  # Weights of another model are refused, naming the field.
  d = tiny(tmp_path / 'd')
  d.init_from = str(tmp_path / 'rel')
  d.model.policy.hidden = 32
  with pytest.raises(ValueError, match='model_config.policy.hidden'):
    loop.run_stage(d, 'policy', progress=False)
  bad = tiny(tmp_path / 'e')
  bad.init_from = str(tmp_path / 'nowhere')
  with pytest.raises(ValueError, match='init_from'):
    T.validate(bad)


def test_susie_variants_drop_alignment_and_use_subprompts():
  c = tiny()
  c.diffusion.variant = 'susie'
  assert T.resolve(c).diffusion.cond_dropout.align == 1.0
  c.diffusion.variant = 'nope'
  with pytest.raises(ValueError, match='diffusion.variant'):
    T.validate(c)
  b = {'prompt_tokens': jnp.full((2, 6), 7), 'prompt_img_ref': jnp.zeros((2, 6), jnp.int32),
       'prompt_mask': jnp.ones((2, 6), bool), 'sub_tokens': jnp.full((2, 3), 9),
       'sub_img_ref': jnp.zeros((2, 3), jnp.int32), 'sub_mask': jnp.ones((2, 3), bool),
       'bank_images': jnp.zeros((2, 1, 1, 4, 4, 3), jnp.uint8), 'bank_mask': jnp.ones((2, 1), bool)}
  p = stages.step_prompt(b, subprompt=True)
  assert p.tokens.shape == (2, 6) and (p.tokens[:, :3] == 9).all() and not p.mask[:, 3:].any()
  assert (stages.step_prompt(b, subprompt=False).tokens == 7).all()


def test_train_all_exports_each_stage_before_the_next_one_runs(tmp_path, monkeypatch):
  """A later stage that dies (a lent machine taken back, a call's timeout) leaves the finished stages'
  releases on disk: train_all exports each stage as soon as it is done, not after the whole run."""
  from experiments import train_all
  c = tiny(tmp_path / 'w')
  plan = [(n, *T.pipeline_stage(c, n)) for n in ('policy', 'abstract')]
  real = loop.run_stage

  def dies_on_abstract(s, stage, **kw):
    if s.policy.head == 'abstract':
      raise RuntimeError('machine taken back')
    return real(s, stage, **kw)

  monkeypatch.setattr(loop, 'run_stage', dies_on_abstract)
  src = source.make_source(c, c.per_device_batch)
  with pytest.raises(RuntimeError, match='taken back'):
    train_all.run_pipeline(plan, src, export_dir=str(tmp_path / 'rel'), progress=False)
  params, manifest = release.load_release(str(tmp_path / 'rel' / 'policy'))
  assert manifest['steps'] == c.steps and not os.path.exists(tmp_path / 'rel' / 'abstract')


def test_on_device_source_flags_the_push_tasks():
  """Block-frame push targets need each transition's task primitive: the on-device source flags the
  sweep tasks (spatula pushes) and no pick-place task."""
  c = tiny()
  src = source.OnDeviceSource(c.env, ('rearrange', 'sweep_without_exceeding', 'sweep_without_touching'), 'L1',
                              episodes=2, refresh_every=0, seed=0, batch_size=4)
  assert src.pushes == [False, True, True]


def test_init_from_grows_released_weights_into_both_concats(tmp_path):
  """init_from over weights without unet.scene_concat and start_concat, into a config with both on
  (scene_concat is the default): the old weights load (conv_in widened), the notes say what grew; a
  switch that is not growable (another width) is still refused."""
  old = tiny(tmp_path / 'a')
  old.model.unet.scene_concat = old.model.unet.start_concat = False
  models_old = models_lib.make_models(T.resolve(old))
  # Shapes only (an init compile per tree is this file's cost in CI); values that differ per leaf.
  shapes = jax.eval_shape(lambda: stages.init_params(models_old, jax.random.key(3), 'diffusion'))
  leaves, tree = jax.tree.flatten(shapes)
  params = tree.unflatten([jnp.full(l.shape, 0.01 * (i + 1), l.dtype) for i, l in enumerate(leaves)])
  _fake_ckpt(tmp_path / 'ck', 'diffusion', old, params)
  release.export(str(tmp_path / 'ck'), str(tmp_path / 'rel'), dtype='float32')
  c = tiny(tmp_path / 'b')
  c.init_from = str(tmp_path / 'rel')
  c.model.unet.start_concat = True
  assert c.model.unet.scene_concat
  model_cfg = T.resolve(c)
  models = models_lib.make_models(model_cfg)
  meta = loop.stage_meta(c, 'diffusion', model_cfg, c.per_device_batch)
  grown, _, notes = loop.init_stage_params(c, 'diffusion', models, model_cfg, meta)
  assert notes['init_from_grown'] == ['scene_concat', 'start_concat']
  flat_old = dict(jax.tree_util.tree_flatten_with_path(params)[0])
  for path, w in jax.tree_util.tree_flatten_with_path(grown)[0]:
    if jax.tree_util.keystr(path) == "['unet']['conv_in']['kernel']":
      assert w.shape[2] == flat_old[path].shape[2] + (4 + 3) * model_cfg.unet.stem ** 2
    else:
      np.testing.assert_array_equal(w, flat_old[path])
  d = tiny(tmp_path / 'd')
  d.init_from, d.model.unet.scene_concat, d.model.unet.base = str(tmp_path / 'rel'), True, 16
  d_cfg = T.resolve(d)
  with pytest.raises(ValueError, match='model_config.unet.base'):
    loop.load_init_from(d, params, loop.stage_meta(d, 'diffusion', d_cfg, d.per_device_batch))
  # A SuSIE-style run from these CoTDiffusion weights: refused, naming the variant, unless
  # init_from_other_variant lets it; then the notes (and so the manifest) say what the weights were.
  su = tiny(tmp_path / 'su')
  su.init_from, su.model.unet.start_concat = str(tmp_path / 'rel'), True
  _, su_cfg = T.pipeline_stage(su, 'susie')
  su_meta = loop.stage_meta(su_cfg, 'diffusion', T.resolve(su_cfg), su.per_device_batch)
  with pytest.raises(ValueError, match='diffusion.variant'):
    loop.load_init_from(su_cfg, grown, su_meta)
  su_cfg.init_from_other_variant = True
  same, su_notes = loop.load_init_from(su_cfg, grown, su_meta)
  assert su_notes['init_from_variant'] == 'cotdiff' and su_notes['init_from_grown'] == ['scene_concat', 'start_concat']
  assert 'init_from_variant' not in notes


def test_a_run_on_datasets_records_their_tasks(tmp_path):
  """Checkpoint metadata names the tasks trained on: the datasets' (once each) when the run reads them,
  not data.tasks (a session-20 run on two rearrange datasets was recorded as all eight tasks)."""
  from envs import dataset
  from envs.tabletop import config as envcfg
  dirs = []
  for task in ('rearrange', 'same_shape', 'rearrange'):
    d = str(tmp_path / task)
    if d not in dirs:
      w = dataset.Writer(d, dataset.make_meta(envcfg.env_config(task), 'train', 0, 1, 1))
      w.write_shard(0, {'frames': np.zeros((1, 2, 2, 8, 16, 3), np.uint8),
                        'actions': np.zeros((1, 1, 6), np.float32), 'success': np.ones(1, bool)})
    dirs.append(d)
  c = tiny(tmp_path)
  c.data.source, c.data.dirs = 'dataset', tuple(dirs)
  assert source.trained_tasks(c) == ['rearrange', 'same_shape']
  assert loop.stage_meta(c, 'policy', T.resolve(c), 4)['tasks'] == ['rearrange', 'same_shape']
  c.data.source = 'synthetic'
  assert source.trained_tasks(c) == list(c.data.tasks)


def test_model_flops_count_each_product_forward_and_backward():
  """cotdiff_jax.train.flops: a convolution and a matrix product count 2 per multiply-add; the backward
  pass of a strided convolution costs twice its forward, not 2 x stride^2 (the dilated input's holes
  are not work); a scan counts its body once per step."""
  from cotdiff_jax.train import flops

  def conv(w, x):
    return jax.lax.conv_general_dilated(x, w, (2, 2), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC'))

  w, x = jnp.ones((3, 3, 4, 8)), jnp.ones((2, 16, 16, 4))
  fwd = 2 * 2 * 8 * 8 * 3 * 3 * 4 * 8
  assert flops.model_flops(conv, w, x) == fwd
  _, vjp = jax.vjp(conv, w, x)
  assert flops.model_flops(vjp, jnp.ones((2, 8, 8, 8))) == 2 * fwd
  a, b = jnp.ones((5, 6, 7)), jnp.ones((7, 3))
  assert flops.model_flops(lambda a, b: a @ b, a, b) == 2 * 5 * 6 * 7 * 3
  scanned = lambda a, b: jax.lax.scan(lambda c, _: (c, c @ b), a, None, length=4)[1]
  assert flops.model_flops(jax.jit(scanned), a, b) == 4 * 2 * 5 * 6 * 7 * 3


def test_bench_counts_model_flops_on_the_reference_path_whatever_kernel_runs():
  """bench_train's MFU (train/bench.py) divides the model's FLOPs, counted on the reference
  implementation: choosing the fused stem changes what is compiled and timed but not the model FLOPs,
  which are near the CPU's compiled count (where XLA counts convolutions, unlike on a GPU)."""
  from cotdiff_jax.train import bench

  c = tiny()
  c.per_device_batch = 2
  rows = {}
  for impl in ('conv', 'fused'):
    c.model.vision.stem_impl = impl
    rows[impl] = bench.bench_stage(c, 'align', steps=1)
  assert rows['fused']['stem_impl'] == 'fused' and rows['conv']['stem_impl'] == 'conv'
  assert rows['conv']['flops_per_step'] > 0
  assert rows['fused']['flops_per_step'] == rows['conv']['flops_per_step']
  assert rows['fused']['flops_compiled'] != rows['conv']['flops_compiled']
  # the CPU also counts elementwise work (layer norms, softmax, the loss), 17% more in this tiny model
  assert 0.75 < rows['conv']['flops_per_step'] / rows['conv']['flops_compiled'] <= 1.0
  c.model.dtype, c.model.unet.attn_impl = 'bfloat16', 'cudnn'
  ref = models_lib.with_reference_kernels(T.resolve(c))
  assert ref.vision.stem_impl == 'conv' and ref.unet.attn_impl == 'xla' and ref.unet.base == c.model.unet.base
  assert c.model.unet.attn_impl == 'cudnn'   # a copy


def test_cudnn_attention_is_refused_off_the_gpu_before_any_work(tmp_path):
  if jax.default_backend() == 'gpu':
    pytest.skip('the check is for machines without an NVIDIA GPU')
  c = tiny(tmp_path / 'run')
  c.model.dtype, c.model.unet.attn_impl = 'bfloat16', 'cudnn'
  with pytest.raises(ValueError, match=r"unet.attn_impl='cudnn'.*attn_impl=xla"):
    loop.run_stage(c, 'diffusion')
  assert not os.path.exists(tmp_path / 'run')


def test_chain_cache_reads_back_what_it_wrote_and_skips_unfinished_writes(tmp_path):
  """load_or_make_chains makes once, then reads the same arrays and dtypes; a temporary file left by an
  interrupted write is never taken for the chains."""
  calls = []

  def make():
    calls.append(1)
    return {'frames': jnp.arange(24, dtype=jnp.uint8).reshape(2, 3, 4), 'ok': jnp.array([True, False])}

  path = str(tmp_path / 'c' / 'rearrange_r0_k.npz')
  os.makedirs(tmp_path / 'c')
  open(path + '.tmp123', 'wb').write(b'half')      # what a killed writer leaves
  first, hit1 = source.load_or_make_chains(path, make)
  again, hit2 = source.load_or_make_chains(path, make)
  assert (hit1, hit2, len(calls)) == (False, True, 1)
  for k in first:
    assert again[k].dtype == first[k].dtype
    np.testing.assert_array_equal(again[k], first[k])


def test_on_device_source_reads_its_cached_rollouts_and_only_its_own(tmp_path, monkeypatch):
  """A second source with the same episodes reads the first one's rollouts without compiling any;
  another seed or tie rule makes its own (the cache key holds both)."""
  from envs import rollout
  c = tiny()
  compiled = []

  def fake_compile(runs, keys):
    compiled.extend(runs)
    return {t: (lambda placed, t=t: {'n': jnp.arange(3) + len(t)}) for t in runs}

  monkeypatch.setattr(rollout, 'compile_in_parallel', fake_compile)
  make = lambda **kw: source.OnDeviceSource(c.env, ('rearrange', 'same_shape'), 'L1', episodes=2, refresh_every=0,
                                            batch_size=4, cache_dir=str(tmp_path), **kw)
  a = make(seed=0).task_chains(0)
  assert compiled == ['rearrange', 'same_shape']
  b_src = make(seed=0)
  b = b_src.task_chains(0)
  assert compiled == ['rearrange', 'same_shape'] and b_src.loaded[0] == ['rearrange', 'same_shape']
  np.testing.assert_array_equal(b['same_shape']['n'], a['same_shape']['n'])
  other = make(seed=1)
  assert other.cache_path('rearrange', 0) != b_src.cache_path('rearrange', 0)
  assert make(seed=0, shuffled_ties=True).cache_path('rearrange', 0) != b_src.cache_path('rearrange', 0)
  assert b_src.cache_path('rearrange', 1) != b_src.cache_path('rearrange', 0)
  other.task_chains(0)
  assert compiled[2:] == ['rearrange', 'same_shape'] and other.loaded[0] == []
