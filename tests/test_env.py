"""The env and batched oracle rollouts end to end (real physics, real rendering), at a small size."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import rollout
from envs.tabletop import assets, config as envcfg, env as envlib
from envs.tabletop.tasks import base


def small_cfg(task, level='L1'):
  c = envcfg.env_config(task, level)
  c.height, c.width = 32, 64
  c.views = ('top',)   # the front view adds a third to every compile and nothing to these checks
  return c


@functools.lru_cache(maxsize=None)
def env_and_rollout(task, level='L1'):
  env = envlib.make_env(task, level, small_cfg(task, level))
  return env, rollout.make_rollout_fn(env)


def chains(task, start, count, level='L1', split='train', seed=0):
  env, run = env_and_rollout(task, level)
  keys = rollout.episode_keys(task, level, split, seed, start, count)
  return jax.tree.map(np.asarray, run(keys))


# One task per primitive in the default run: rearrange (pick-place; the tests below compile its rollout
# anyway) and sweep_without_touching (push, the longest constraints chain); the others under -m slow.
# The kinematic oracle tests cover every task's plan, so a reasoning task here would add only a ~100 s
# compile of the same pick-place physics to CI.
IN_DEFAULT_RUN = ('rearrange', 'sweep_without_touching')


@pytest.mark.parametrize('task', [t if t in IN_DEFAULT_RUN else pytest.param(t, marks=pytest.mark.slow)
                                  for t in envcfg.TASKS])
def test_oracle_solves_a_small_batch_of_every_task(task):
  c = chains(task, 0, 4)
  assert c['success'].all(), (task, c['failure'], c['num_steps'])
  n = c['action_valid'].sum(1)
  np.testing.assert_array_equal(n, c['num_steps'])
  # every valid step moved something and its change mask is non-empty
  assert (c['moved'].any(-1) | ~c['action_valid']).all()
  assert (c['change_mask'].any((2, 3, 4)) == c['action_valid']).all()
  assert c['frames'].dtype == np.uint8 and c['frame_ids'].dtype == np.uint8


def test_same_seed_same_arrays_and_batch_size_does_not_change_the_scene():
  a = chains('rearrange', 0, 4)
  b = chains('rearrange', 0, 4)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  env, _ = env_and_rollout('rearrange')
  single = jax.jit(env.reset)(envlib.episode_key('rearrange', 'L1', 'train', 0, 2))
  np.testing.assert_array_equal(np.asarray(single.spec.init_pose), a['init_pose'][2])
  np.testing.assert_array_equal(np.asarray(single.spec.prompt_tokens), a['prompt_tokens'][2])
  np.testing.assert_array_equal(np.asarray(single.bank_images), a['bank_images'][2])
  np.testing.assert_array_equal(np.asarray(single.obs['rgb']), a['frames'][2, 0])


def test_bad_actions_are_clipped_or_refused_never_nan():
  env, _ = env_and_rollout('rearrange')
  reset = jax.jit(env.reset)
  step = jax.jit(env.step)
  s = reset(envlib.episode_key('rearrange', 'L1', 'train', 0, 0))
  nan = step(s, jnp.full((6,), jnp.nan))
  assert bool(nan.info['refused']) and not bool(nan.info['clipped'])
  np.testing.assert_array_equal(np.asarray(nan.data.qpos), np.asarray(s.data.qpos))
  assert int(nan.info['steps']) == 1
  far = step(s, jnp.array([5.0, -9.0, 0.0, 0.5, 0.0, 0.0]))
  assert bool(far.info['clipped']) and not bool(far.info['refused'])
  assert np.isfinite(np.asarray(far.data.qpos)).all()
  huge = step(s, jnp.array([1e30, 1e30, 1e30, -1e30, 1e30, -1e30]))
  assert np.isfinite(np.asarray(huge.data.qpos)).all()


def test_finished_episode_does_not_change():
  env, _ = env_and_rollout('rearrange')
  step = jax.jit(env.step)
  s = jax.jit(env.reset)(envlib.episode_key('rearrange', 'L1', 'train', 0, 1))
  for _ in range(env.max_oracle_steps):
    s = step(s, env.task.oracle(s.spec, env.obj_state(s), s.progress))
  assert bool(s.done) and bool(s.info['success'])
  after = step(s, jnp.array([0.5, 0.0, 0.0, 0.3, 0.3, 1.0]))
  for x, y in zip(jax.tree.leaves(s), jax.tree.leaves(after)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_step_limit_ends_an_episode_with_its_reason():
  env, _ = env_and_rollout('rearrange')
  step = jax.jit(env.step)
  s = jax.jit(env.reset)(envlib.episode_key('rearrange', 'L1', 'train', 0, 3))
  idle = jnp.array([0.26, -0.49, 0.0, 0.26, -0.49, 0.0])  # a corner where nothing stands
  for _ in range(env.step_limit):
    s = step(s, idle)
  assert bool(s.done) and not bool(s.info['success'])
  assert int(s.info['failure']) == base.FAILURE_INDEX['step_limit']
  assert int(s.info['steps']) == env.step_limit


@pytest.mark.parametrize('task', envcfg.TASKS)
def test_train_and_eval_splits_never_share_a_scene_and_train_never_sees_heldout(task):
  env, _ = env_and_rollout(task)
  n = 200
  sample = jax.jit(jax.vmap(lambda k: env.task.sample(k, 'L1', env.cfg)))
  tr = sample(rollout.episode_keys(task, 'L1', 'train', 0, 0, n))
  ev = sample(rollout.episode_keys(task, 'L1', 'eval', 0, 0, n))
  sig = lambda s: {np.asarray(p).round(5).tobytes() for p in s.init_pose}
  assert not sig(tr) & sig(ev)
  held_pair = assets.heldout_pairings()
  shape, tex, act = map(np.asarray, (tr.shape, tr.texture, tr.active))
  heldout_shapes = set(assets.PICKABLE_HELDOUT) | set(assets.BASES_HELDOUT)
  assert not np.isin(shape[act], list(heldout_shapes)).any()
  kp = env.num_pickable
  if task not in ('sweep_without_exceeding', 'sweep_without_touching'):
    pick = act[:, :kp]
    assert not held_pair[shape[:, :kp][pick], tex[:, :kp][pick]].any()


def test_change_mask_comes_from_ids_of_moved_objects():
  ids_a = jnp.zeros((1, 4, 4), jnp.uint8).at[0, 0, 0].set(1).at[0, 3, 3].set(2)
  ids_b = jnp.zeros((1, 4, 4), jnp.uint8).at[0, 1, 1].set(1).at[0, 3, 3].set(2)
  m = np.asarray(rollout.change_mask(ids_a, ids_b, jnp.array([True, False])))
  assert m[0, 0, 0] and m[0, 1, 1] and not m[0, 3, 3] and m.sum() == 2


def test_an_oracle_still_going_after_its_steps_is_a_failure_with_a_reason():
  import types
  final = types.SimpleNamespace(
      done=jnp.array([True, False, True, False]),
      info={'success': jnp.array([True, False, False, False]),
            'failure': jnp.array([0, 0, base.FAILURE_INDEX['wrong_order'], base.FAILURE_INDEX['step_limit']],
                                 jnp.int32)})
  got = np.asarray(rollout._with_unfinished(final))
  np.testing.assert_array_equal(got, [0, base.FAILURE_INDEX['oracle_unfinished'], base.FAILURE_INDEX['wrong_order'],
                                      base.FAILURE_INDEX['step_limit']])
