"""The constraints family (sweep tasks): sampling, oracle, checks, monitor, prompts. Kinematic, no physics."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base
from envs.tabletop.tasks import constraints as C

TASKS = (C.SWEEP_WITHOUT_EXCEEDING, C.SWEEP_WITHOUT_TOUCHING)
FI = base.FAILURE_INDEX


@functools.lru_cache(maxsize=None)
def _runner(task):
  cfg = config.env_config(task.name, 'L1')

  def one(key, allowed):
    spec = task.sample_with_textures(key, allowed, cfg)
    out = C.kinematic_episode(task, spec, task.max_oracle_steps + 1, substeps=6)
    return spec, out
  return jax.jit(jax.vmap(one, in_axes=(0, None)))


BATCH = 250   # one compiled batch size serves every level


@functools.lru_cache(maxsize=None)
def _episodes(task, level, n, seed=0):
  keys = jax.random.split(jax.random.PRNGKey(seed), n).reshape(n // BATCH, BATCH, -1)
  allowed = jnp.asarray(C.allowed_textures(level))
  parts = [jax.tree.map(np.asarray, _runner(task)(k, allowed)) for k in keys]
  return jax.tree.map(lambda *a: np.concatenate(a), *parts)


@functools.lru_cache(maxsize=None)
def _sampler(task):
  return jax.jit(lambda k: task.sample(k, 'L1', config.env_config(task.name, 'L1')))


def _spec(task, seed=0):
  return _sampler(task)(jax.random.PRNGKey(seed))


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
@pytest.mark.parametrize('level,n', [('L1', 1000), ('L2', 250), ('L3-object', 250), ('L3-combo', 250)])
def test_oracle_succeeds_within_step_budget(task, level, n):
  spec, out = _episodes(task, level, n)
  # Every seed is in the denominator, sampling failures included.
  ok = out['success'] & ~spec.sampling_failed
  assert ok.mean() >= 0.99, (level, ok.mean(), np.bincount(out['failure']))
  assert out['steps'].max() <= config.MAX_ORACLE_STEPS[task.name]
  # The goal count is met exactly and no distractor moved.
  count = out['progress'][:, 1]
  np.testing.assert_array_equal(count[out['success']], spec.goal['count'][out['success']])
  dis = spec.goal['distractor']
  moved = np.linalg.norm(out['obj'].pos[:, :, :2] - spec.init_pose[:, :C.KP, :2], axis=-1)
  assert (moved[dis] < 1e-6).all()


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_sampling_follows_vima(task):
  spec, _ = _episodes(task, 'L1', 1000)
  n = spec.goal['num_targets']
  frac = np.bincount(n, minlength=4)[1:] / len(n)
  np.testing.assert_allclose(frac, [0.5, 0.25, 0.25], atol=0.05)
  assert (spec.goal['count'] <= n).all() and (spec.goal['count'] >= 1).all()
  np.testing.assert_array_equal(spec.active[:, :C.KP].sum(1), 2 * n)
  assert spec.active[:, C.KP:].all()
  blocks = spec.active[:, :C.KP]
  assert (spec.shape[:, :C.KP][blocks] == assets.SHAPE_INDEX['small_block']).all()
  tex = spec.texture[:, :C.KP]
  tgt = spec.goal['target']
  assert (tex[:, 0:1] == np.where(tgt, tex, tex[:, 0:1])).all()          # one target texture
  assert all(len(set(t[d])) <= 1 and t[0] not in set(t[d]) for t, d in zip(tex, spec.goal['distractor']))
  # Targets and distractors on opposite sides, all inside the workspace.
  y = spec.init_pose[:, :C.KP, 1]
  side = spec.goal['side'][:, None]
  assert ((y * side > 0) == tgt)[blocks].all()
  assert sorted(set(spec.sampling_tries.tolist()))[0] >= 2


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_pairings_per_level(task):
  held = assets.heldout_pairings()
  for level in ('L1', 'L3-combo', 'L2', 'L3-object'):
    spec, _ = _episodes(task, level, 1000 if level == 'L1' else 250)
    on = spec.active
    pairs_held = held[spec.shape[on], spec.texture[on]]
    if level in ('L1', 'L3-combo'):
      assert not pairs_held.any(), level
    else:
      assert pairs_held.all(), level


def test_prompts_read_as_vima():
  for task, rule in zip(TASKS, ('exceeding', 'touching')):
    spec, _ = _episodes(task, 'L1', 1000)
    seen = set()
    for i in range(40):
      s = prompts.to_string(spec.prompt_tokens[i], spec.prompt_img_ref[i], spec.prompt_mask[i])
      det = s.split()[1]
      seen.add(det)
      assert s == f'Sweep {det} [img:obj0] into [img:obj6] without {rule} [img:obj7].'
      n, count = spec.goal['num_targets'][i], spec.goal['count'][i]
      assert count == {'any': 1, 'one': 1, 'two': 2, 'three': 3, 'all': n}[det]
    assert seen == set(C.DET_WORDS)


def test_push_action_moves_block_to_goal_and_sweeps_what_is_in_front():
  xy = np.array([[0.6, 0.1], [0.5, 0.11], [0.5, 0.25], [0.8, 0.1], [0, 0], [0, 0]], np.float32)
  obj = base.ObjState(pos=jnp.concatenate([jnp.asarray(xy), jnp.zeros((6, 1))], -1),
                      yaw=jnp.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), quat=base.yaw_quat(jnp.zeros(6)))
  active = jnp.array([True, True, True, True, False, False])
  action = C.push_action(jnp.array([0.6, 0.1]), jnp.array([0.4, 0.1]))
  new, path, _ = C.kinematic_push(obj, action, active)
  p = np.asarray(new.pos[:, :2])
  np.testing.assert_allclose(p[0], [0.4, 0.1], atol=1e-5)                     # pushed block on its goal
  np.testing.assert_allclose(p[1], [0.4 - C.S, 0.11], atol=1e-5)              # block ahead carried in front
  np.testing.assert_allclose(p[2:4], xy[2:4], atol=1e-6)                     # beside and behind: untouched
  assert abs(float(base.wrap_angle(4 * (new.yaw[0] - np.pi)))) < 1e-5        # turned flush to the plate
  np.testing.assert_allclose(np.asarray(path[-1]), np.asarray(new.pos), atol=1e-6)
  # The clearance the oracle uses sees the carried block and not the far one.
  assert float(C.push_clearance(jnp.array([0.6, 0.1]), jnp.array([0.4, 0.1]), jnp.asarray(xy[1:2]),
                                jnp.array([True]))) <= 0.0
  assert float(C.push_clearance(jnp.array([0.6, 0.1]), jnp.array([0.4, 0.1]), jnp.asarray(xy[2:3]),
                                jnp.array([True]))) > 0.05


def _state(xy, yaw=None):
  xy = jnp.asarray(xy, jnp.float32)
  yaw = jnp.zeros(xy.shape[0]) if yaw is None else jnp.asarray(yaw, jnp.float32)
  return base.ObjState(pos=jnp.concatenate([xy, jnp.zeros((xy.shape[0], 1))], -1), yaw=yaw,
                       quat=base.yaw_quat(yaw))


def _spec_with(task, n, count):
  for seed in range(200):
    spec = _spec(task, seed)
    if int(spec.goal['num_targets']) == n and int(spec.goal['count']) == count:
      return spec
  raise AssertionError('no such episode')


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_check_decides_constructed_states(task):
  spec = _spec_with(task, 3, 2)
  g = spec.goal
  zone, line = np.asarray(g['zone']), np.asarray(g['line'])
  slots = np.asarray(g['slots'])
  far = np.asarray(spec.init_pose[:C.KP, :2])
  no_flags = jnp.zeros((base.NUM_MONITOR,), bool)
  prog = task.init_progress(spec)

  def run(xy, yaw=None, flags=no_flags):
    obj = _state(xy, yaw)
    s, f, _ = task.check(spec, obj, prog, flags | task.monitor(spec, obj.pos, obj.quat))
    return bool(s), int(f)

  def milestones(xy):
    _, _, p = task.check(spec, _state(xy), prog, no_flags)
    return tuple(map(int, task.milestones(spec, p)))

  two_in = far.copy(); two_in[0], two_in[1] = slots[0], slots[2]
  assert run(two_in) == (True, 0)
  one_in = far.copy(); one_in[0] = slots[0]
  assert [milestones(xy) for xy in (far, one_in, two_in)] == [(0, 2), (1, 2), (2, 2)]
  assert run(far) == (False, 0)
  three_in = two_in.copy(); three_in[2] = slots[1]
  assert run(three_in) == (False, FI['too_many_in_zone'])
  assert milestones(three_in) == (2, 2)           # one too many: the count asked for stays met
  dis = two_in.copy(); dis[3] = [zone[0], zone[1] + zone[4] + C.HALF - 0.005]       # a distractor's edge in
  assert run(dis) == (False, FI['distractor_in_goal'])
  flagged = no_flags.at[base.MONITOR_FLAGS.index('zone_entered')].set(True)
  assert run(two_in, flags=flagged) == (False, FI['distractor_in_goal'])        # entered mid-push
  oow = two_in.copy(); oow[2] = [0.8, 0.0]
  assert run(oow) == (False, FI['out_of_workspace'])
  on_line = two_in.copy(); on_line[2] = [line[0] + line[3] + C.HALF - 0.002, line[1]]
  code = FI['constraint_touched'] if task.touching else FI['constraint_crossed']
  assert run(on_line) == (False, code)
  near_line = two_in.copy(); near_line[2] = [line[0] + line[3] + C.HALF + 0.004, line[1] + 0.03]
  assert run(near_line)[1] != code
  # A rotated block at the same centre reaches further (45 deg: half diagonal).
  yaw = np.zeros(C.KP); yaw[2] = np.pi / 4
  assert run(near_line, yaw)[1] == code
  if not task.touching:                                                    # beyond the line, not on it
    past = two_in.copy(); past[2] = [line[0] - 0.04, 0.0]
    assert run(past) == (False, FI['constraint_crossed'])


def test_touching_monitor_flags_a_block_passing_over_the_line():
  task = C.SWEEP_WITHOUT_TOUCHING
  spec = _spec_with(task, 1, 1)
  line = np.asarray(spec.goal['line'])
  xy = np.asarray(spec.init_pose[:C.KP, :2]).copy()
  xy[0] = [line[0] + 0.15, line[1]]                # in front of the line, in its shadow
  obj = _state(xy)
  # Straight through the line into the rectangle: the keyframe is clean, a physics step was not.
  goal = np.asarray(spec.goal['slots'][1])
  new, path, yaw_path = C.kinematic_push(obj, C.push_action(jnp.asarray(xy[0]), jnp.asarray(goal)),
                                         spec.active[:C.KP], 12)
  end = task.monitor(spec, new.pos, new.quat)
  assert not bool(end[1])
  flags = jax.vmap(lambda p, y: task.monitor(spec, p, base.yaw_quat(y)))(path, yaw_path).any(0)
  assert bool(flags[1])
  s, f, _ = task.check(spec, new, task.init_progress(spec), flags)
  assert not bool(s) and int(f) == FI['constraint_touched']
  # The oracle instead leaves the shadow sideways first.
  i, wp, phase = task._plan(spec, obj)
  assert int(i) == 0 and int(phase) == C.OUT_OF_SHADOW
  assert abs(float(wp[1])) >= task.layout.lane_y - 1e-6


@pytest.mark.parametrize('task', TASKS, ids=lambda t: t.name)
def test_subprompts_follow_the_oracle(task):
  spec, out = _episodes(task, 'L1', 1000)
  cfg = config.env_config(task.name, 'L1')
  words = set(prompts.vocabulary())
  for i in np.where(spec.goal['num_targets'] == 3)[0][:3]:
    sp = jax.tree.map(lambda a: jnp.asarray(a[i]), spec)
    obj = C.initial_obj_state(sp)
    prog = sp and task.init_progress(sp)
    for step in range(int(out['steps'][i])):
      tok, ref, mask = task.subprompt(sp, obj, prog, cfg.subprompt_len)
      s = prompts.to_string(tok, ref, mask)
      blk, _, phase = task._plan(sp, obj)
      expect = {C.INTO: f'Push [img:obj{int(blk)}] into [img:obj6].'}
      if task.touching:
        d = 'east' if sp.goal['side'] > 0 else 'west'
        expect[C.OUT_OF_SHADOW] = f'Push [img:obj{int(blk)}] {d} of [img:obj7].'
        expect[C.TO_LANE] = f'Push [img:obj{int(blk)}] {d} of [img:obj6].'
      assert s == expect[int(phase)], s
      assert all(w.lower() in words for w in s.rstrip('.').split() if not w.startswith('['))
      np.testing.assert_allclose(np.asarray(task.oracle(sp, obj, prog)), out['actions'][i, step], atol=1e-5)
      obj, _, _ = C.kinematic_push(obj, task.oracle(sp, obj, prog), sp.active[:C.KP])


def test_episode_is_a_pure_function_of_the_key():
  task = C.SWEEP_WITHOUT_EXCEEDING
  spec, _ = _episodes(task, 'L1', 1000)
  again = _spec(task, 0)
  first = jax.tree.map(lambda a: a[0], spec)
  keys = jax.random.split(jax.random.PRNGKey(0), 1000)
  one = task.sample(keys[0], 'L1', config.env_config(task.name, 'L1'))
  for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(first)):
    np.testing.assert_allclose(np.asarray(a), b, atol=1e-6)
  assert not np.allclose(np.asarray(again.init_pose), first.init_pose)
