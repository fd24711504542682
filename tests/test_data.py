"""Mixing keyframe chains of tasks from different families (other slot counts, chain lengths, banks)."""
import numpy as np
import pytest

from cotdiff_jax import data as datalib


def _chain(e, n, k, bank, v=1, h=4, w=8, l=6, ls=3, seed=0):
  rng = np.random.default_rng(seed)
  moved = np.zeros((e, n, k), bool)
  moved[:, :, k - 1] = True                      # the last slot moves: its shape gives the symmetry
  shape = np.zeros((e, k), np.int32)
  shape[:, k - 1] = 1
  return {
      'frames': rng.integers(0, 255, (e, n + 1, v, h, w, 3), np.uint8),
      'change_mask': rng.random((e, n, v, h, w)) < 0.5, 'action_valid': np.ones((e, n), bool),
      'actions': rng.random((e, n, 6)).astype(np.float32), 'moved': moved,
      'prompt_tokens': np.ones((e, l), np.int32), 'prompt_img_ref': np.zeros((e, l), np.int32),
      'prompt_mask': np.ones((e, l), bool),
      'bank_images': rng.integers(0, 255, (e, bank, v, h, w, 3), np.uint8), 'bank_mask': np.ones((e, bank), bool),
      'sub_tokens': np.ones((e, n, ls), np.int32), 'sub_img_ref': np.zeros((e, n, ls), np.int32),
      'sub_mask': np.ones((e, n, ls), bool), 'shape': shape, 'success': np.ones((e,), bool)}


def test_concat_chains_pads_slots_steps_and_banks():
  a, b = _chain(2, 3, 4, 5, seed=1), _chain(3, 5, 6, 7, seed=2)
  out = datalib.concat_chains([a, b])
  assert out['moved'].shape == (5, 5, 6) and out['frames'].shape[:2] == (5, 6)
  assert out['bank_images'].shape[1] == 7 and out['actions'].shape == (5, 5, 6)
  # a's episodes: its own data first, padding after (no valid step, no moved object, no bank entry)
  np.testing.assert_array_equal(out['frames'][:2, :4], a['frames'])
  np.testing.assert_array_equal(out['frames'][:2, 4:], np.repeat(a['frames'][:, -1:], 2, 1))
  assert not out['action_valid'][:2, 3:].any() and out['action_valid'][2:].all()
  assert not out['moved'][:2, :, 4:].any() and out['moved'][:2, :3, 3].all()
  assert not out['bank_mask'][:2, 5:].any()
  np.testing.assert_array_equal(out['frames'][2:], b['frames'])
  sym = datalib.moved_symmetry(a)
  np.testing.assert_array_equal(out['step_symmetry'][:2, :3], sym)


def test_push_flags_follow_each_part_into_the_batch():
  """concat_chains' per-part push flags become one flag per episode, and sample_transitions hands each
  transition its episode's flag (block-frame push targets depend on it)."""
  import jax
  a, b = _chain(2, 3, 4, 5, seed=1), _chain(3, 3, 4, 5, seed=2)
  out = datalib.concat_chains([a, b], push=[False, True])
  np.testing.assert_array_equal(out['push'], [False, False, True, True, True])
  assert not datalib.concat_chains([a, b])['push'].any()
  with pytest.raises(ValueError, match='2 parts'):
    datalib.concat_chains([a, b], push=[True])
  batch = datalib.sample_transitions(datalib.to_device(out), jax.random.PRNGKey(0), 64)
  pushed = np.asarray(batch['push'])
  # Episodes of b (the pushing part) are told apart by their actions, which a's never equal.
  from_b = (np.asarray(batch['action'])[:, None] == b['actions'].reshape(-1, 6)[None]).all(-1).any(-1)
  np.testing.assert_array_equal(pushed, from_b)
  assert 0 < pushed.sum() < 64


def test_order_free_parts_allow_every_later_object_worded_the_same():
  """A batch's sub_allowed: in episodes of an order-free part the objects of the step and of every later
  step worded the same; elsewhere the step's own. Step k of these chains puts object k + 1 into slot 4."""
  import jax
  from envs.tabletop import prompts
  def with_subprompts(c):
    n = c['actions'].shape[1]
    subs = [prompts.build('put {obj} into {base} .', 8, images=dict(obj=k + 1, base=4)) for k in range(n)]
    e = c['actions'].shape[0]
    return dict(c, **{f: np.broadcast_to(np.stack([np.asarray(s[j]) for s in subs]), (e, n, 8))
                      for j, f in enumerate(('sub_tokens', 'sub_img_ref', 'sub_mask'))})
  a, b = with_subprompts(_chain(2, 3, 4, 5, seed=1)), with_subprompts(_chain(3, 3, 4, 5, seed=2))
  out = datalib.concat_chains([a, b], order_free=[False, True])
  np.testing.assert_array_equal(out['order_free'], [False, False, True, True, True])
  batch = jax.device_get(datalib.sample_transitions(datalib.to_device(out), jax.random.PRNGKey(1), 64))
  from_b = (batch['action'][:, None] == b['actions'].reshape(-1, 6)[None]).all(-1).any(-1)
  assert 0 < from_b.sum() < 64
  for allowed, step, free in zip(batch['sub_allowed'], batch['step'], from_b):
    slot = np.arange(5)
    want = (slot >= step + 1) & (slot <= 3) if free else slot == step + 1
    np.testing.assert_array_equal(allowed, want)


def test_sub_done_marks_the_bank_objects_moved_before_the_step():
  """Step k of this chain moves pickable k (bank slot k + 1), step 2 moves pickable 0 again: at step i the
  done slots are those of the objects moved at steps < i, never the goal scene's slot 0."""
  import jax
  c = _chain(2, 3, 4, 6, seed=3)
  moved = np.zeros_like(c['moved'])
  moved[:, 0, 0] = moved[:, 1, 1] = moved[:, 2, 0] = True
  c['moved'] = moved
  batch = jax.device_get(datalib.sample_transitions(datalib.to_device(c), jax.random.PRNGKey(0), 32))
  want = {0: [0, 0, 0, 0, 0, 0], 1: [0, 1, 0, 0, 0, 0], 2: [0, 1, 1, 0, 0, 0]}
  assert set(batch['step'].tolist()) == {0, 1, 2}
  for done, step in zip(batch['sub_done'], batch['step']):
    np.testing.assert_array_equal(done, np.asarray(want[int(step)], bool))


def test_concat_chains_refuses_nothing_it_cannot_pad():
  a = _chain(1, 3, 4, 5)
  with pytest.raises(ValueError):
    datalib.pad_steps(a, 2)
  with pytest.raises(ValueError):
    datalib.pad_bank(a, 4)


def test_oracle_stats_count_every_episode_and_merge():
  from envs import rollout
  from envs.tabletop.tasks import base
  code = base.FAILURE_INDEX['step_limit']
  a = {'success': np.array([1, 0, 1], bool), 'failure': np.array([0, code, 0]),
       'sampling_failed': np.array([0, 0, 1], bool), 'unsettled': np.eye(3, 4, dtype=bool),
       'action_valid': np.ones((3, 4), bool), 'num_steps': np.array([2, 4, 3]),
       'clipped': np.zeros((3, 4), bool)}
  s = rollout.oracle_stats(a)
  assert s['episodes'] == 3 and s['oracle_successes'] == 2 and s['failures'] == {'step_limit': 1}
  assert s['sampling_failed'] == 1 and s['unsettled_keyframes'] == 3 and s['keyframes'] == 12
  m = rollout.merge_oracle_stats([s, s])
  assert m['episodes'] == 6 and m['failures'] == {'step_limit': 2}
  assert m['oracle_success_rate'] == s['oracle_success_rate'] and m['mean_oracle_steps'] == 3.0


def test_planner_subgoals_travel_only_when_every_part_has_them():
  import jax
  a, b = _chain(2, 3, 4, 5, seed=1), _chain(3, 5, 4, 5, seed=2)
  for p, seed in ((a, 3), (b, 4)):
    p[datalib.IMAGINED_FIELD] = np.random.default_rng(seed).integers(
        0, 255, p['frames'][:, 1:].shape, np.uint8)
  assert datalib.IMAGINED_FIELD not in datalib.concat_chains([_chain(2, 3, 4, 5), _chain(1, 3, 4, 5)])
  with pytest.raises(ValueError, match='1 of 2 chains hold planner_subgoals'):
    datalib.concat_chains([a, _chain(1, 3, 4, 5)])
  out = datalib.concat_chains([a, b])
  got = out[datalib.IMAGINED_FIELD]
  assert got.shape == (5, 5) + a['frames'].shape[2:]
  np.testing.assert_array_equal(got[:2, :3], a[datalib.IMAGINED_FIELD])
  assert not got[:2, 3:].any()                       # padded steps hold no subgoal
  batch = datalib.sample_transitions(datalib.to_device(out), jax.random.PRNGKey(0), 32)
  # Each transition's imagined subgoal is its own (episode, step)'s: find it by its action.
  acts = out['actions'].reshape(-1, 6)
  idx = (np.asarray(batch['action'])[:, None] == acts[None]).all(-1).argmax(-1)
  np.testing.assert_array_equal(np.asarray(batch['ximag']), got.reshape((-1,) + got.shape[2:])[idx])
  assert 'ximag' not in datalib.sample_transitions(datalib.to_device(datalib.concat_chains([_chain(2, 3, 4, 5)])),
                                                   jax.random.PRNGKey(0), 4)


def test_policy_subgoal_mixes_true_and_imagined_by_share():
  import jax
  import jax.numpy as jnp
  from cotdiff_jax.train import stages
  true = jnp.zeros((400, 1, 2, 2, 3), jnp.uint8)
  batch = {'xnext': true, 'ximag': true + 7}
  key = jax.random.PRNGKey(3)
  assert stages.policy_subgoal(batch, key, 0.0) is true
  np.testing.assert_array_equal(stages.policy_subgoal(batch, key, 1.0), batch['ximag'])
  mixed = np.asarray(stages.policy_subgoal(batch, key, 0.25))
  share = (mixed[:, 0, 0, 0, 0] == 7).mean()
  assert 0.15 < share < 0.35 and ((mixed == 0) | (mixed == 7)).all()
  assert (mixed.reshape(400, -1) == mixed.reshape(400, -1)[:, :1]).all()   # whole images, not pixels
  np.testing.assert_array_equal(mixed, stages.policy_subgoal(batch, key, 0.25))
  with pytest.raises(ValueError, match='imagine_subgoals'):
    stages.policy_subgoal({'xnext': true}, key, 0.5)


def test_imagined_shard_stops_at_the_last_step_any_episode_made():
  from cotdiff_jax.eval import chains
  chain = _chain(3, 5, 4, 5)
  chain['action_valid'][:] = False
  chain['action_valid'][0, :2] = chain['action_valid'][1, :1] = True
  calls = []

  def generate(params, c, keys, mode):
    calls.append((c['frames'].shape[1], mode, len(keys)))
    return np.full((3, c['frames'].shape[1] - 1) + c['frames'].shape[2:], 9, np.uint8)
  out = chains.imagined_shard(generate, None, chain, 32, seed=0)
  assert calls == [(3, 'teacher_forced', 3)] and out.shape == (3, 5) + chain['frames'].shape[2:]
  assert (out[:, :2] == 9).all() and not out[:, 2:].any()
  chain['action_valid'][:] = False
  assert not chains.imagined_shard(generate, None, chain, 0, seed=0).any() and len(calls) == 1
