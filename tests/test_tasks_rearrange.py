"""The rearrange family: sampling, oracle (kinematic), checks, prompts."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base, common
from envs.tabletop.tasks import rearrange as R

CFG = config.env_config()
SEEDS = 1000
TASKS = (R.REARRANGE, R.REARRANGE_THEN_RESTORE)


@functools.lru_cache(maxsize=None)
def _episodes_fn(task):
  """One compile per task serves every level: the pairing matrix is an argument."""
  def one(key, allowed):
    spec = task.sample_with_pairings(key, allowed, CFG)
    return spec, R.kinematic_episode(task, spec, config.STEP_LIMIT[task.name], R.KP)
  return jax.jit(jax.vmap(one, in_axes=(0, None)))


@functools.lru_cache(maxsize=None)
def _episodes(task, level, seed=0):
  keys = jax.random.split(jax.random.PRNGKey(seed), SEEDS)
  spec, out = _episodes_fn(task)(keys, jnp.asarray(assets.allowed_pairings(level)))
  return jax.tree.map(np.asarray, spec), jax.tree.map(np.asarray, out)


@pytest.mark.parametrize('level', ['L1', 'L2', 'L3-object'])
@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_oracle_succeeds_kinematically(task, level):
  spec, out = _episodes(task, level)
  # Denominator: every seed, including those whose placement budget ran out.
  assert out['success'].mean() >= 0.99, (task.name, level, out['success'].mean(), np.bincount(out['failure']))
  assert spec.sampling_failed.mean() < 0.02
  assert out['steps'].max() <= config.MAX_ORACLE_STEPS[task.name]
  # Steps: one per dragged object (twice when restoring), one more to clear a blocking distractor.
  n = spec.goal['num_dragged']
  expect = n * (2 if task.restore else 1) + spec.goal['distractor_on_target']
  ok = out['success']
  np.testing.assert_array_equal(out['steps'][ok], expect[ok])


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_sampling_statistics(task):
  spec, _ = _episodes(task, 'L1')
  n = spec.goal['num_dragged']
  freq = np.bincount(n, minlength=4)[1:] / SEEDS
  np.testing.assert_allclose(freq, [0.4, 0.4, 0.2], atol=0.05)
  single = n == 1
  assert abs(spec.goal['distractor_on_target'][single].mean() - 0.5) < 0.07
  assert not spec.goal['distractor_on_target'][~single].any()
  # Active slots: the dragged ones, plus the distractor in slot 1 when one object is dragged.
  np.testing.assert_array_equal(spec.active.sum(1), np.where(single, 2, n))
  np.testing.assert_array_equal(spec.scene_active, spec.goal['dragged'])
  # Distinct shapes among active slots; the distractor sits exactly on target 0 when so drawn.
  for i in range(200):
    s = spec.shape[i][spec.active[i]]
    assert len(set(s.tolist())) == len(s)
  on = spec.goal['distractor_on_target']
  np.testing.assert_allclose(spec.init_pose[on, 1, :2], spec.goal['target'][on, 0, :2])
  # Starts keep clear of every target (so no dragged object starts inside its success radius).
  ok = ~spec.sampling_failed
  d = np.linalg.norm(spec.goal['start'][:, :, None, :2] - spec.goal['target'][:, None, :, :2], axis=-1)
  drag = spec.goal['dragged']
  pair = drag[:, :, None] & drag[:, None, :]
  assert (d[pair & ok[:, None, None]] >= 2 * R.SPACING_RADIUS - 1e-5).all()
  assert common.in_workspace(jnp.asarray(spec.init_pose[:, :, :2]))[spec.active].all()


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_levels_hold_out_shapes_and_pairings(task):
  held_pairs = assets.heldout_pairings()
  held_shapes = np.array(assets.PICKABLE_HELDOUT)
  for level in ('L1', 'L2', 'L3-object'):
    spec, _ = _episodes(task, level)
    s, t = spec.shape[spec.active], spec.texture[spec.active]
    if level == 'L1':
      assert not np.isin(s, held_shapes).any() and not held_pairs[s, t].any()
      assert np.isin(s, assets.PICKABLE_TRAIN).all()
    elif level == 'L2':
      assert np.isin(s, assets.PICKABLE_TRAIN).all() and held_pairs[s, t].all()
    else:
      assert np.isin(s, held_shapes).all()


def test_same_episode_whatever_the_batch():
  spec, _ = _episodes(R.REARRANGE, 'L1')
  key = jax.random.split(jax.random.PRNGKey(0), SEEDS)[3]
  one = jax.jit(lambda k: R.REARRANGE.sample(k, 'L1', CFG))(key)
  for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(spec)):
    np.testing.assert_allclose(np.asarray(x), y[3], atol=1e-6)


def test_prompts_render():
  spec, _ = _episodes(R.REARRANGE, 'L1')
  assert prompts.to_string(spec.prompt_tokens[0], spec.prompt_img_ref[0], spec.prompt_mask[0]) == \
      'Rearrange to this [img:scene].'
  spec, _ = _episodes(R.REARRANGE_THEN_RESTORE, 'L1')
  assert prompts.to_string(spec.prompt_tokens[0], spec.prompt_img_ref[0], spec.prompt_mask[0]) == \
      'Rearrange objects to this setup [img:scene] and then restore.'


# ---- constructed states ------------------------------------------------------------------------------
def _spec_with(task, n_dragged, on_target, seed=0):
  spec, _ = _episodes(task, 'L1')
  idx = np.where((spec.goal['num_dragged'] == n_dragged) & (spec.goal['distractor_on_target'] == on_target)
                 & ~spec.sampling_failed)[0][seed]
  return jax.tree.map(lambda x: jnp.asarray(x[idx]), spec)


def _state(xy, yaw=None):
  xy = jnp.asarray(xy, jnp.float32)
  yaw = jnp.zeros(xy.shape[0]) if yaw is None else jnp.asarray(yaw, jnp.float32)
  return base.ObjState(pos=jnp.concatenate([xy, jnp.zeros_like(xy[:, :1])], -1), yaw=yaw,
                       quat=base.yaw_quat(yaw))


NO_FLAGS = jnp.zeros((base.NUM_MONITOR,), bool)
OUT_FLAG = NO_FLAGS.at[base.MONITOR_FLAGS.index('out_of_workspace')].set(True)


@functools.lru_cache(maxsize=None)
def _jit(task, method):
  if method == 'step':
    def step(spec, obj, progress):
      obj = common.kinematic_pick_place(obj, task.oracle(spec, obj, progress), spec.active[:R.KP])
      return (obj,) + task.check(spec, obj, progress, NO_FLAGS)
    return jax.jit(step)
  if method == 'subprompt':
    return jax.jit(lambda spec, obj, p: task.subprompt(spec, obj, p, CFG.subprompt_len))
  return jax.jit(getattr(task, method))


def _check(task, spec, xy, progress=None, flags=NO_FLAGS):
  progress = task.init_progress(spec) if progress is None else progress
  s, f, p = _jit(task, 'check')(spec, _state(xy), progress, flags)
  return bool(s), int(f), p


def test_check_rearrange_constructed():
  task = R.REARRANGE
  spec = _spec_with(task, 2, False)
  tgt, start = spec.goal['target'][:, :2], spec.goal['start'][:, :2]
  at_goal = tgt.at[2:].set(start[2:])
  assert _check(task, spec, at_goal)[:2] == (True, 0)
  assert _check(task, spec, at_goal.at[1].add(jnp.array([0.09, 0.0])))[0]          # inside 0.10 m
  assert not _check(task, spec, at_goal.at[1].add(jnp.array([0.11, 0.0])))[0]      # outside
  assert not _check(task, spec, start)[0]
  assert _check(task, spec, at_goal, flags=OUT_FLAG)[:2] == (False, base.FAILURE_INDEX['out_of_workspace'])

  spec = _spec_with(task, 1, False)
  tgt, start = spec.goal['target'][:, :2], spec.goal['start'][:, :2]
  done = start.at[0].set(tgt[0])
  assert _check(task, spec, done)[0]
  # distractor within 0.10 m of the target (dragged object beside it) / of the dragged object
  assert not _check(task, spec, done.at[1].set(tgt[0] + jnp.array([0.0, 0.08])))[0]
  assert not _check(task, spec, done.at[0].set(tgt[0] + jnp.array([0.06, 0.0]))
                    .at[1].set(tgt[0] + jnp.array([0.15, 0.0])))[0]
  assert _check(task, spec, done.at[1].set(tgt[0] + jnp.array([0.0, 0.2])))[0]


def test_check_restore_constructed():
  task = R.REARRANGE_THEN_RESTORE
  spec = _spec_with(task, 1, True)
  tgt, start = spec.goal['target'][:, :2], spec.goal['start'][:, :2]
  park = spec.goal['park']
  # At reset everything is at its start: the restore condition holds but phase 1 was never reached.
  s, f, p = _check(task, spec, start)
  assert (s, f, int(p[0])) == (False, 0, 0)
  phase1 = start.at[0].set(tgt[0]).at[1].set(park)
  s, f, p1 = _check(task, spec, phase1)
  assert (s, f, int(p1[0])) == (False, 0, 1)
  # Back at the start with the distractor still parked: success.
  s, f, p2 = _check(task, spec, start.at[1].set(park), progress=p1)
  assert (s, f, int(p2[0])) == (True, 0, 2)
  # milestones: the phases done, of two (plain rearrange records none: only success counts)
  assert [tuple(map(int, task.milestones(spec, q))) for q in (p, p1, p2)] == [(0, 2), (1, 2), (2, 2)]
  assert tuple(map(int, R.REARRANGE.milestones(spec, p2))) == (0, 1)
  # VIMA's flaw, fixed: the distractor restored onto its start (= the phase-1 target) is fine.
  assert _check(task, spec, start, progress=p1)[0]
  # Dragged object not back yet / too close to the distractor.
  assert not _check(task, spec, phase1, progress=p1)[0]
  assert not _check(task, spec, start.at[1].set(start[0] + jnp.array([0.07, 0.0])), progress=p1)[0]
  assert _check(task, spec, start, progress=p1, flags=OUT_FLAG)[:2] == (
      False, base.FAILURE_INDEX['out_of_workspace'])


def test_monitor_flags_out_of_workspace():
  spec = _spec_with(R.REARRANGE, 1, False)
  st = _state(spec.init_pose[:, :2])
  assert not R.REARRANGE.monitor(spec, st.pos, st.quat).any()
  pos = st.pos.at[1, 1].set(0.6)
  flags = R.REARRANGE.monitor(spec, pos, st.quat)
  assert flags[0] and not flags[1:].any()
  # inactive slots never raise the flag
  assert not R.REARRANGE.monitor(spec, st.pos.at[3, 0].set(5.0), st.quat).any()


def _run_from(task, spec, obj, progress, steps):
  """Kinematic oracle loop from an arbitrary state (policy errors in between)."""
  for i in range(steps):
    obj, s, f, progress = _jit(task, 'step')(spec, obj, progress)
    if s:
      return i + 1
  return None


def test_oracle_replans_after_policy_mistakes():
  task = R.REARRANGE
  spec = _spec_with(task, 2, False)
  tgt, start = spec.goal['target'][:, :2], spec.goal['start'][:, :2]
  # object 1 dropped on object 0's target: it goes to its own target first, then object 0.
  xy = start.at[1].set(tgt[0] + jnp.array([0.02, 0.0]))
  assert _run_from(task, spec, _state(xy), task.init_progress(spec), 4) == 2
  spec = _spec_with(task, 1, False)
  tgt, start = spec.goal['target'][:, :2], spec.goal['start'][:, :2]
  # a distractor moved next to the target: cleared away, then the object placed.
  xy = start.at[1].set(tgt[0] + jnp.array([0.0, 0.12]))
  assert _run_from(task, spec, _state(xy), task.init_progress(spec), 4) == 2
  # rotation: the oracle turns the object to the target yaw modulo its symmetry.
  obj = _state(start)
  moved = _jit(task, 'step')(spec, obj, task.init_progress(spec))[0]
  order = assets.SYMMETRY_ORDER[int(spec.shape[0])]
  assert float(base.yaw_error(moved.yaw[0], spec.goal['target'][0, 2], order)) < 1e-4
  np.testing.assert_allclose(moved.pos[0, :2], spec.goal['target'][0, :2])


def test_subprompts():
  task = R.REARRANGE
  spec = _spec_with(task, 1, True)
  obj = _state(spec.init_pose[:, :2])
  p = task.init_progress(spec)
  sub = _jit(task, 'subprompt')
  assert prompts.to_string(*sub(spec, obj, p)) == 'Move [img:obj1] away.'
  obj = _jit(task, 'step')(spec, obj, p)[0]
  assert prompts.to_string(*sub(spec, obj, p)) == 'Put [img:obj0] as in [img:scene].'
  obj = _jit(task, 'step')(spec, obj, p)[0]
  # restoring (progress phase 1): the object goes back to its start
  assert prompts.to_string(*sub(spec, obj, p.at[0].set(1))) == 'Restore [img:obj0].'
