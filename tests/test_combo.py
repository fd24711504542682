"""L3-combo wrapper and the task registry."""
import dataclasses
import functools
import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base, combo, registry
from envs.tabletop.tasks import rearrange as R

CFG = config.env_config()
SEEDS = 1000
NAMES = ('rearrange', 'rearrange_then_restore')
NO_FLAGS = jnp.zeros((base.NUM_MONITOR,), bool)


@functools.lru_cache(maxsize=None)
def _episodes(name):
  task = registry.get_task(name, 'L3-combo')
  def one(key):
    spec = task.sample(key, 'L3-combo', CFG)
    return spec, R.kinematic_episode(task, spec, config.STEP_LIMIT[name] + config.COMBO_EXTRA_STEPS, R.KP)
  keys = jax.random.split(jax.random.PRNGKey(11), SEEDS)
  spec, out = jax.jit(jax.vmap(one))(keys)
  return task, jax.tree.map(np.asarray, spec), jax.tree.map(np.asarray, out)


@pytest.mark.parametrize('name', NAMES)
def test_combo_oracle_succeeds_kinematically(name):
  task, spec, out = _episodes(name)
  assert out['success'].mean() >= 0.99, (name, out['success'].mean(), np.bincount(out['failure']))
  assert out['steps'].max() <= task.max_oracle_steps == config.MAX_ORACLE_STEPS[name] + 1
  assert spec.sampling_failed.mean() < 0.02
  # The last step is the appended instruction: the base needs one step fewer.
  n = spec.goal['num_dragged']
  base_steps = n * (2 if name == 'rearrange_then_restore' else 1) + spec.goal['distractor_on_target']
  ok = out['success']
  np.testing.assert_array_equal(out['steps'][ok], base_steps[ok] + 1)
  kind = spec.goal['combo_kind']
  assert 0.4 < (kind == combo.STACK).mean() < 0.6
  # the final states satisfy the appended instruction
  a, b = spec.goal['combo_a'], spec.goal['combo_b']
  i = np.arange(SEEDS)
  stack = ok & (kind == combo.STACK)
  np.testing.assert_allclose(out['obj'].pos[i, a, 2][stack], assets.PICKABLE_HEIGHT, atol=1e-6)
  assert (np.linalg.norm(out['obj'].pos[i, a, :2] - out['obj'].pos[i, b, :2], axis=-1)[stack] < 1e-5).all()


@pytest.mark.parametrize('name', NAMES)
def test_combo_sampling(name):
  task, spec, _ = _episodes(name)
  # L1 shapes and pairings only
  s, t = spec.shape[spec.active], spec.texture[spec.active]
  assert np.isin(s, assets.PICKABLE_TRAIN).all() and not assets.heldout_pairings()[s, t].any()
  a, b, kind = spec.goal['combo_a'], spec.goal['combo_b'], spec.goal['combo_kind']
  i = np.arange(SEEDS)
  assert spec.active[i, a].all()
  stack = kind == combo.STACK
  assert spec.active[i, b][stack].all() and (a != b)[stack].all()
  # rotated objects: never round, and the angle is visible (>= 30 deg from every symmetry multiple)
  rot = ~stack
  order = assets.SYMMETRY_ORDER[spec.shape[i, a]][rot]
  assert (order > 0).all()
  angle = spec.goal['combo_angle'][rot]
  err = np.asarray(base.yaw_error(jnp.asarray(angle), 0.0, jnp.asarray(order)))
  assert (err >= np.deg2rad(30) - 1e-5).all()
  deg = np.round(np.rad2deg(angle)).astype(int)
  assert set(deg.tolist()) <= set(range(15, 181, 15)) and len(set(deg.tolist())) >= 6
  # prompts: the base prompt, then the appended instruction naming the right bank images
  base_str = ('Rearrange to this [img:scene].' if name == 'rearrange' else
              'Rearrange objects to this setup [img:scene] and then restore.')
  for j in range(40):
    text = prompts.to_string(spec.prompt_tokens[j], spec.prompt_img_ref[j], spec.prompt_mask[j])
    if stack[j]:
      assert text == f'{base_str} then stack [img:obj{a[j]}] on [img:obj{b[j]}].'
    else:
      d = int(np.round(np.rad2deg(spec.goal['combo_angle'][j])))
      assert text == f'{base_str} then rotate [img:obj{a[j]}] by {d} degrees.'


def test_visible_angles_table():
  vis = combo.visible_angles()
  deg = combo.ANGLES_DEG
  assert not vis[0].any()                                         # round: never
  assert set(deg[vis[4]]) == {30, 45, 60, 120, 135, 150}          # square-like, period 90
  assert set(deg[vis[5]]) == {30, 105, 180}                      # period 72
  assert set(deg[vis[1]]) == set(range(30, 181, 15))


def _constructed(kind):
  task, spec, _ = _episodes('rearrange')
  j = int(np.where((spec.goal['combo_kind'] == kind) & (spec.goal['num_dragged'] == 2))[0][0])
  spec = jax.tree.map(lambda x: jnp.asarray(x[j]), spec)
  return task, spec


def _obj(xy, yaw, z=None):
  xy = jnp.asarray(xy, jnp.float32)
  z = jnp.zeros(xy.shape[0]) if z is None else jnp.asarray(z, jnp.float32)
  yaw = jnp.asarray(yaw, jnp.float32)
  return base.ObjState(pos=jnp.concatenate([xy, z[:, None]], -1), yaw=yaw, quat=base.yaw_quat(yaw))


@functools.lru_cache(maxsize=None)
def _check_fn(task):
  return jax.jit(task.check)


def test_check_rotate_constructed():
  task, spec = _constructed(combo.ROTATE)
  check = _check_fn(task)
  g = spec.goal
  a = int(g['combo_a'])
  tgt = g['target']
  done_xy, done_yaw = tgt[:, :2], tgt[:, 2]
  p0 = task.init_progress(spec)
  assert p0.shape == (base.PROGRESS_SIZE + combo.COMBO_WORDS,)
  # the appended goal met before the base task is done never counts
  turned = done_yaw.at[a].add(g['combo_angle'])
  s, f, p = check(spec, _obj(g['start'][:, :2], g['start'][:, 2].at[a].add(g['combo_angle'])), p0, NO_FLAGS)
  assert not s and int(p[base.PROGRESS_SIZE]) == 0
  s, f, p1 = check(spec, _obj(done_xy, done_yaw), p0, NO_FLAGS)
  assert not s and f == 0 and int(p1[base.PROGRESS_SIZE]) == 1
  assert check(spec, _obj(done_xy, turned), p1, NO_FLAGS)[0]
  off = jnp.deg2rad(12.0)
  assert check(spec, _obj(done_xy, turned.at[a].add(off)), p1, NO_FLAGS)[0]         # within 15 deg
  assert not check(spec, _obj(done_xy, turned.at[a].add(-2.5 * off)), p1, NO_FLAGS)[0]
  assert not check(spec, _obj(done_xy, done_yaw), p1, NO_FLAGS)[0]                 # not turned
  assert not check(spec, _obj(done_xy.at[a].add(0.06), turned), p1, NO_FLAGS)[0]    # moved away
  # after the base is done, moving other objects off their targets no longer matters ...
  assert check(spec, _obj(g['start'][:, :2].at[a].set(done_xy[a]), turned), p1, NO_FLAGS)[0]
  # ... but leaving the workspace still fails
  out = NO_FLAGS.at[0].set(True)
  assert tuple(map(int, check(spec, _obj(done_xy, turned), p1, out)[:2])) == (
      0, base.FAILURE_INDEX['out_of_workspace'])


def test_check_stack_constructed():
  task, spec = _constructed(combo.STACK)
  check = _check_fn(task)
  g = spec.goal
  a, b = int(g['combo_a']), int(g['combo_b'])
  done_xy, yaw = g['target'][:, :2], g['target'][:, 2]
  p0 = task.init_progress(spec)
  _, _, p1 = check(spec, _obj(done_xy, yaw), p0, NO_FLAGS)
  on_b = done_xy.at[a].set(done_xy[b] + 0.03)
  h = assets.PICKABLE_HEIGHT
  z = jnp.zeros(R.KP).at[a].set(h)
  assert check(spec, _obj(on_b, yaw, z), p1, NO_FLAGS)[0]
  assert check(spec, _obj(on_b, yaw, z.at[a].add(0.008)), p1, NO_FLAGS)[0]
  assert not check(spec, _obj(on_b, yaw, z.at[a].add(0.02)), p1, NO_FLAGS)[0]     # not resting on b
  assert not check(spec, _obj(on_b, yaw, jnp.zeros(R.KP)), p1, NO_FLAGS)[0]       # beside b
  assert not check(spec, _obj(done_xy.at[a].set(done_xy[b] + 0.06), yaw, z), p1, NO_FLAGS)[0]
  # stacked, but the base task was never done
  assert not check(spec, _obj(on_b, yaw, z), p0, NO_FLAGS)[0]


def test_combo_subprompts():
  task, spec = _constructed(combo.STACK)
  g = spec.goal
  a, b = int(g['combo_a']), int(g['combo_b'])
  sub = jax.jit(lambda s, o, p: task.subprompt(s, o, p, CFG.subprompt_len))
  obj = _obj(g['start'][:, :2], g['start'][:, 2])
  p0 = task.init_progress(spec)
  assert prompts.to_string(*sub(spec, obj, p0)) == 'Put [img:obj0] as in [img:scene].'
  _, _, p1 = _check_fn(task)(spec, _obj(g['target'][:, :2], g['target'][:, 2]), p0, NO_FLAGS)
  assert prompts.to_string(*sub(spec, obj, p1)) == f'Stack [img:obj{a}] on [img:obj{b}].'


@dataclasses.dataclass(frozen=True)
class _FakeSweep:
  name: str = 'sweep_without_exceeding'
  family: str = 'constraints'
  primitive: str = 'push'


def test_no_combo_for_sweep_tasks():
  with pytest.raises(ValueError, match='L3-combo'):
    combo.Combo(_FakeSweep())
  if importlib.util.find_spec('envs.tabletop.tasks.constraints') is not None:
    for name in ('sweep_without_exceeding', 'sweep_without_touching'):
      with pytest.raises(ValueError, match='L3-combo'):
        registry.get_task(name, 'L3-combo')


def test_registry():
  assert registry.get_task('rearrange', 'L1') is R.REARRANGE
  assert registry.get_task('rearrange_then_restore', 'L2') is R.REARRANGE_THEN_RESTORE
  c = registry.get_task('rearrange', 'L3-combo')
  assert isinstance(c, combo.Combo) and c.base is R.REARRANGE and c.name == 'rearrange'
  with pytest.raises(ValueError, match='unknown task'):
    registry.get_task('stack_blocks', 'L1')
  with pytest.raises(ValueError, match='unknown level'):
    registry.get_task('rearrange', 'L4')
  assert registry.task_names() == config.TASKS
  # every listed task resolves once its family module exists
  for name in config.TASKS:
    module = registry._MODULE_OF_FAMILY[config.FAMILY_OF_TASK[name]]
    if importlib.util.find_spec(module) is None:
      continue
    task = registry.get_task(name, 'L1')
    assert task.name == name and task.family == config.FAMILY_OF_TASK[name]


def test_tasks_at_level_match_where_combo_exists_and_eval_refuses_others_up_front():
  from envs.tabletop import config as envcfg
  from experiments.configs import eval as eval_configs
  buildable = []
  for name in envcfg.TASKS:
    try:
      registry.get_task(name, 'L3-combo')
      buildable.append(name)
    except ValueError:
      pass
  assert tuple(buildable) == registry.tasks_at_level('L3-combo')
  # The six pick-place tasks; the two sweeps (push, constraints family) have no combo.
  assert set(buildable) == {t for t in envcfg.TASKS if envcfg.FAMILY_OF_TASK[t] != 'constraints'}
  assert len(buildable) == 6
  assert registry.tasks_at_level('L2') == tuple(envcfg.TASKS)
  c = eval_configs.get_config('tiny')
  c.level, c.tasks = 'L3-combo', ('rearrange', 'sweep_without_exceeding')
  with pytest.raises(ValueError, match='tasks that exist at L3-combo'):
    eval_configs.validate(c)


def test_combo_split_counts_each_episode_under_its_appended_instruction():
  from cotdiff_jax.eval import combo_split
  from envs import rollout
  n, success = 8, '11010010'
  task = registry.get_task('rearrange', 'L3-combo')
  keys = rollout.episode_keys('rearrange', 'L3-combo', 'eval', 0, 0, n)
  spec = jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda k: task.sample(k, 'L3-combo', CFG)))(keys))
  from_text = np.array([' then stack ' in prompts.to_string(spec.prompt_tokens[j], spec.prompt_img_ref[j],
                                                           spec.prompt_mask[j]) for j in range(n)])
  kinds = combo_split.appended_kinds('rearrange', 0, n)
  np.testing.assert_array_equal(kinds == combo.STACK, from_text)
  assert 0 < from_text.sum() < n                      # both kinds occur, so a swap would show
  won = np.array([c == '1' for c in success])
  doc = {'level': 'L3-combo', 'split': 'eval', 'benchmark_version': CFG.version, 'method': 'cotdiff',
         'outcomes': [{'task': 'rearrange', 'seed': 0, 'episodes': n, 'successes': int(won.sum()),
                       'success_by_episode': success}]}
  out = combo_split.split(doc)
  assert out['all'] == out['rearrange']
  for kind, sel in (('stack', from_text), ('rotate', ~from_text)):
    cell = out['rearrange'][kind]
    assert (cell['successes'], cell['episodes']) == (int(won[sel].sum()), int(sel.sum()))
    assert cell['low'] <= cell['rate'] <= cell['high']
  with pytest.raises(ValueError, match='L3-combo'):
    combo_split.split(dict(doc, level='L1'))
  with pytest.raises(ValueError, match='per-episode'):
    bare = {k: v for k, v in doc['outcomes'][0].items() if k != 'success_by_episode'}
    combo_split.split(dict(doc, outcomes=[bare]))
