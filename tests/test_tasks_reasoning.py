"""Reasoning family (same_texture, same_shape, manipulate_old_neighbor, pick_in_order_then_restore):
kinematic oracle success over 1000 seeds per level, level splits, prompts, constructed checks."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base, common
from envs.tabletop.tasks import reasoning as R

SEEDS = 1000
LEVELS = assets.LEVELS
F = base.FAILURE_INDEX
KP = R.KP


@functools.lru_cache(maxsize=None)
def episodes(name):
  """All levels in one compile: the level enters as traced tables."""
  task, cfg = R.get(name), config.env_config(name)
  tables = jax.tree_util.tree_map(jnp.asarray, R.stacked_level_tables(LEVELS))

  def one(key, lv):
    return R.run_episode_kinematic(task, key, jax.tree_util.tree_map(lambda x: x[lv], tables), cfg)

  keys = jax.random.split(jax.random.key(7), SEEDS * len(LEVELS))
  lv = jnp.repeat(jnp.arange(len(LEVELS)), SEEDS)
  out = jax.jit(jax.vmap(one))(keys, lv)
  out = jax.tree_util.tree_map(np.asarray, out)
  return {level: jax.tree_util.tree_map(lambda x: x[i * SEEDS:(i + 1) * SEEDS], out)
          for i, level in enumerate(LEVELS)}


def spec_at(out, i):
  return jax.tree_util.tree_map(lambda x: jnp.asarray(x[i]), out['spec'])


def prompt_str(spec):
  return prompts.to_string(spec.prompt_tokens, spec.prompt_img_ref, spec.prompt_mask)


def obj_state(pos_xy, yaw):
  pos_xy = jnp.asarray(pos_xy, jnp.float32)
  pos = jnp.concatenate([pos_xy, jnp.zeros_like(pos_xy[:, :1])], -1)
  yaw = jnp.asarray(yaw, jnp.float32)
  return base.ObjState(pos=pos, yaw=yaw, quat=base.yaw_quat(yaw))


def start_state(spec):
  return R.initial_obj_state(spec)


def moved(obj, k, xy, yaw=None):
  pos = obj.pos.at[k, :2].set(jnp.asarray(xy, jnp.float32))
  y = obj.yaw if yaw is None else obj.yaw.at[k].set(yaw)
  return base.ObjState(pos=pos, yaw=y, quat=base.yaw_quat(y))


NO_FLAGS = jnp.zeros((base.NUM_MONITOR,), bool)


def boxes_overlap(xy, yaw, active, gap):
  """bool [B]: some pair of active proxy squares (half PICKABLE_HALF + gap / 2) overlaps (separating axes)."""
  h = assets.PICKABLE_HALF + 0.5 * gap
  axes = np.stack([np.cos(yaw), np.sin(yaw)], -1)                        # [B, K, 2] local x
  axes = np.concatenate([axes, np.stack([-axes[..., 1], axes[..., 0]], -1)], 1)  # [B, 2K, 2]
  corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) * h
  c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
  pts = xy[:, :, None, :] + np.stack([c * corners[:, 0] - s * corners[:, 1],
                                      s * corners[:, 0] + c * corners[:, 1]], -1)  # [B, K, 4, 2]
  n = xy.shape[1]
  out = np.zeros(xy.shape[0], bool)
  for i in range(n):
    for j in range(i + 1, n):
      sep = np.zeros(xy.shape[0], bool)
      for ax in (axes[:, i], axes[:, n + i], axes[:, j], axes[:, n + j]):
        pi = np.einsum('bcd,bd->bc', pts[:, i], ax); pj = np.einsum('bcd,bd->bc', pts[:, j], ax)
        sep |= (pi.max(1) < pj.min(1)) | (pj.max(1) < pi.min(1))
      out |= ~sep & active[:, i] & active[:, j]
  return out


@pytest.mark.parametrize('name', list(R.TASKS))
def test_oracle_succeeds_at_every_level(name):
  for level in LEVELS:
    out = episodes(name)[level]
    rate = out['success'].mean()   # denominator: every seed, sampling failures included
    assert rate >= 0.99, (level, rate, np.bincount(out['failure']))
    assert out['spec'].sampling_failed.mean() <= 0.01
    limit = config.MAX_ORACLE_STEPS[name] + (config.COMBO_EXTRA_STEPS if level == 'L3-combo' else 0)
    assert out['num_steps'].max() <= limit, level
    assert out['num_steps'][out['success']].min() == limit  # these oracles never get lucky early
    # no two collision proxies overlap (with a 5 mm gap), at the start or at the end, unless the
    # placement budget ran out (then the sampler keeps its last candidate and says so)
    act = out['spec'].active[:, :KP]
    for t in (0, -1):
      bad = boxes_overlap(out['obj_pos'][:, t, :, :2], out['obj_yaw'][:, t], act, 0.005)
      assert not (bad & ~out['spec'].sampling_failed).any(), level


def _pairs(spec, slots):
  return spec.shape[:, slots], spec.texture[:, slots], spec.active[:, slots]


@pytest.mark.parametrize('name', list(R.TASKS))
def test_level_splits(name):
  held_pair = assets.heldout_pairings()
  for level in LEVELS:
    spec = episodes(name)[level]['spec']
    s, t, a = spec.shape[:, :KP][spec.active[:, :KP]], spec.texture[:, :KP][spec.active[:, :KP]], None
    bs, bt = spec.shape[:, KP:][spec.active[:, KP:]], spec.texture[:, KP:][spec.active[:, KP:]]
    if name == 'pick_in_order_then_restore':  # only the prompt's bases follow the level's pairing rule
      named = np.zeros(R.KF, bool); named[:3] = True
      nbs = spec.shape[:, KP:][:, named].ravel(); nbt = spec.texture[:, KP:][:, named].ravel()
    else:
      nbs, nbt = bs, bt
    if level in ('L1', 'L3-combo'):
      assert np.isin(s, assets.PICKABLE_TRAIN).all() and not held_pair[s, t].any()
      assert np.isin(bs, assets.BASES_TRAIN).all() and not held_pair[bs, bt].any()
    elif level == 'L2':
      assert np.isin(s, assets.PICKABLE_TRAIN).all() and held_pair[s, t].all()
      assert np.isin(bs, assets.BASES_TRAIN).all() and held_pair[nbs, nbt].all()
    else:
      assert np.isin(s, assets.PICKABLE_HELDOUT).all()
      assert np.isin(bs, assets.BASES_HELDOUT).all()
    if level == 'L3-combo':
      assert (assets.SYMMETRY_ORDER[s] != assets.CONTINUOUS).all()
    # held-out shapes show up at L3-object, and many train shapes / textures elsewhere
    assert len(np.unique(s)) >= (4 if level == 'L3-object' else 5)
    assert len(np.unique(t)) >= 10


def test_traced_levels_match_static_levels():
  name, cfg = 'same_texture', config.env_config('same_texture', 'L2')
  out = episodes(name)['L2']
  keys = jax.random.split(jax.random.key(7), SEEDS * len(LEVELS))[SEEDS:SEEDS + 3]
  spec = jax.jit(jax.vmap(lambda k: R.get(name).sample(k, 'L2', cfg)))(keys)
  for f in ('shape', 'texture', 'init_pose', 'prompt_tokens', 'prompt_img_ref'):
    np.testing.assert_allclose(np.asarray(getattr(spec, f)), getattr(out['spec'], f)[:3], atol=1e-6)


def test_group_semantics():
  for name in ('same_texture', 'same_shape'):
    for level in LEVELS:
      spec = episodes(name)[level]['spec']
      assert (spec.active.sum(1) == 4).all() and spec.active[:, [0, 1, 2, KP]].all()
      key = spec.texture if name == 'same_texture' else assets.SHAPE_PROFILE[spec.shape]
      assert (key[:, 0] == key[:, KP]).all() and (key[:, 1] == key[:, KP]).all()
      assert (key[:, 2] != key[:, KP]).all()
      # distinct shape-texture pairs; objects start outside the success radius
      assert ((spec.shape[:, 0] != spec.shape[:, 1]) | (spec.texture[:, 0] != spec.texture[:, 1])).all()
      d = np.linalg.norm(spec.init_pose[:, :3, :2] - spec.init_pose[:, KP:KP + 1, :2], axis=-1)
      assert (d > spec.goal['radius'][:, None] + 0.05).all()
      assert np.isclose(spec.goal['radius'][spec.shape[:, KP] == assets.SHAPE_INDEX['bowl']], 0.0875).all()


def test_neighbor_semantics():
  for level in LEVELS:
    spec = episodes('manipulate_old_neighbor')[level]['spec']
    g = spec.goal
    n = np.arange(len(g['direction']))
    xy_d = spec.init_pose[n, g['dragged_obj'], :2]
    xy_n = spec.init_pose[n, g['neighbor_obj'], :2]
    step = np.array([[-0.125, 0], [0.125, 0], [0, -0.25], [0, 0.25]])[g['direction']]
    np.testing.assert_allclose(xy_n - xy_d, step, atol=1e-6)
    assert (spec.active[:, :5].all(1) & ~spec.active[:, 5]).all()
    np.testing.assert_allclose(spec.init_pose[:, KP, :2], np.broadcast_to([0.5, 0.25], (len(n), 2)))
    pairs = spec.shape[:, :5] * 100 + spec.texture[:, :5]
    assert all(len(set(p)) == 5 for p in pairs)
    assert np.bincount(g['direction'], minlength=4).min() > 0.1 * len(n)


def test_order_semantics():
  for level in LEVELS:
    spec = episodes('pick_in_order_then_restore')[level]['spec']
    assert spec.active[:, KP:].all() and spec.active[:, 0].all() and not spec.active[:, 1:KP].any()
    assert (spec.shape[:, KP:] == spec.shape[:, KP:KP + 1]).all()
    assert all(len(set(t)) == 6 for t in spec.texture[:, KP:])
    np.testing.assert_allclose(spec.init_pose[:, 0, :2], spec.init_pose[:, KP, :2])
    # from 0.3.0 on the object never wears a base's texture (it would vanish on it in the top view)
    assert not (spec.texture[:, :1] == spec.texture[:, KP:]).any()
    grid = {(x, y) for x in (0.375, 0.625) for y in (-0.25, 0.0, 0.25)}
    for p in spec.init_pose[:5, KP:, :2]:
      assert {(round(float(a), 3), round(float(b), 3)) for a, b in p} == grid


def test_older_benchmark_version_keeps_its_episodes():
  """0.2.0 stays selectable: same bases and poses as 0.3.0, only the object's texture draw differs
  (and it can match a base there, as the published 0.2.0 numbers had it)."""
  task, keys = R.get('pick_in_order_then_restore'), jax.random.split(jax.random.key(3), 64)
  specs = {}
  for version in ('0.2.0', '0.3.0'):
    cfg = config.env_config('pick_in_order_then_restore')
    cfg.version = version
    specs[version] = jax.tree_util.tree_map(
        np.asarray, jax.jit(jax.vmap(lambda k: task.sample(k, 'L1', cfg)))(keys))
  old, new = specs['0.2.0'], specs['0.3.0']
  np.testing.assert_array_equal(old.texture[:, KP:], new.texture[:, KP:])
  np.testing.assert_array_equal(old.init_pose, new.init_pose)
  assert (old.texture[:, :1] == old.texture[:, KP:]).any(1).sum() >= 5
  assert not (new.texture[:, :1] == new.texture[:, KP:]).any()
  bad = config.env_config('pick_in_order_then_restore')
  bad.version = '0.1.0'
  with pytest.raises(ValueError, match=r"version='0.1.0' is invalid"):
    config.validate_env_config(bad)


def test_prompts_render():
  for level in ('L1', 'L3-combo'):
    combo = level == 'L3-combo'
    for name, want in (
        ('same_texture', 'Put all objects with the same texture as [img:obj6] into it'),
        ('same_shape', 'Put all objects with the same profile as [img:obj6] into it')):
      spec = spec_at(episodes(name)[level], 0)
      tail = f' then rotate [img:obj2] by {round(np.rad2deg(float(spec.goal["rot_angle"])))} degrees.'
      assert prompt_str(spec) == want + (tail if combo else '.')
    spec = spec_at(episodes('manipulate_old_neighbor')[level], 3)
    g = spec.goal
    d = R.DIRECTIONS[int(g['direction'])]
    want = (f'First put [img:obj{int(g["dragged_obj"])}] into [img:obj6] then put the object that was '
            f'previously at its {d} into the same [img:obj6]')
    if combo:
      want += f' then rotate [img:obj{int(g["rot_obj"])}] by {round(np.rad2deg(float(g["rot_angle"])))} degrees'
    assert prompt_str(spec) == want + '.'
    spec = spec_at(episodes('pick_in_order_then_restore')[level], 0)
    want = 'Put [img:obj0] into [img:obj7] then [img:obj8]. finally restore it into its original container'
    assert prompt_str(spec).startswith(want)


def _check(name):
  return jax.jit(lambda spec, obj, progress, flags: R.get(name).check(spec, obj, progress, flags))


def test_group_checks():
  for name in ('same_texture', 'same_shape'):
    check = _check(name)
    spec = spec_at(episodes(name)['L1'], 0)
    p0 = R.get(name).init_progress(spec)
    b = spec.init_pose[KP, :2]
    r = float(spec.goal['radius'])
    obj = start_state(spec)
    s, f, _ = check(spec, obj, p0, NO_FLAGS)
    assert not s and f == 0
    one = moved(obj, 0, b + jnp.array([0.0, 0.5 * r]))
    s, f, p = check(spec, one, p0, NO_FLAGS)
    assert not s and f == 0 and p[R.P_MAIN] == 1
    assert tuple(map(int, R.get(name).milestones(spec, p))) == (1, int(spec.goal['dragged'].sum()))
    both = moved(one, 1, b - jnp.array([0.5 * r, 0.0]))
    s, f, _ = check(spec, both, p0, NO_FLAGS)
    assert s and f == 0
    s, f, _ = check(spec, moved(both, 1, b + jnp.array([0.0, r + 0.01])), p0, NO_FLAGS)
    assert not s and f == 0   # just outside the radius
    s, f, _ = check(spec, moved(both, 2, b + jnp.array([0.0, -0.9 * r])), p0, NO_FLAGS)
    assert not s and f == F['distractor_in_goal']
    s, f, _ = check(spec, moved(one, 2, b + jnp.array([0.9 * r, 0.0])), p0, NO_FLAGS)
    assert not s and f == F['distractor_in_goal']
    s, f, _ = check(spec, both, p0, NO_FLAGS.at[0].set(True))
    assert not s and f == F['out_of_workspace']
    s, f, _ = check(spec, moved(one, 2, (0.8, 0.0)), p0, NO_FLAGS)
    assert f == F['out_of_workspace']
  # a bowl's radius is 0.0875
  out = episodes('same_texture')['L1']
  i = int(np.argmax(out['spec'].shape[:, KP] == assets.SHAPE_INDEX['bowl']))
  spec = spec_at(out, i)
  assert spec.shape[KP] == assets.SHAPE_INDEX['bowl']
  b = spec.init_pose[KP, :2]
  obj = moved(moved(start_state(spec), 0, b + jnp.array([0.0, 0.08])), 1, b)
  check = _check('same_texture')
  assert check(spec, obj, jnp.zeros(8, jnp.int32), NO_FLAGS)[0]
  assert not check(spec, moved(obj, 0, b + jnp.array([0.0, 0.095])), jnp.zeros(8, jnp.int32), NO_FLAGS)[0]


def test_neighbor_checks():
  name = 'manipulate_old_neighbor'
  check = _check(name)
  spec = spec_at(episodes(name)['L1'], 1)
  d, n = int(spec.goal['dragged_obj']), int(spec.goal['neighbor_obj'])
  b = spec.init_pose[KP, :2]
  obj = start_state(spec)
  p = R.get(name).init_progress(spec)
  s, f, p_n = check(spec, moved(obj, n, b), p, NO_FLAGS)
  assert not s and f == F['neighbor_first']
  s, f, p1 = check(spec, moved(obj, d, b + jnp.array([0.0, 0.06])), p, NO_FLAGS)
  assert not s and f == 0 and p1[R.P_EVER] == 1
  both = moved(moved(obj, d, b + jnp.array([0.0, 0.06])), n, b - jnp.array([0.0, 0.06]))
  s, f, _ = check(spec, both, p1, NO_FLAGS)
  assert s and f == 0
  # the dragged object taken out again: the neighbour may go in, but success needs both inside
  s, f, _ = check(spec, moved(obj, n, b), p1, NO_FLAGS)
  assert not s and f == 0
  s, f, _ = check(spec, moved(both, n, b + jnp.array([0.11, 0.0])), p1, NO_FLAGS)
  assert not s and f == 0
  spare = int(spec.goal['rot_obj'])
  assert spare not in (d, n)
  s, f, _ = check(spec, moved(both, spare, b + jnp.array([0.08, 0.0])), p1, NO_FLAGS)
  assert not s and f == F['distractor_in_goal']


def test_order_checks():
  name = 'pick_in_order_then_restore'
  check = _check(name)
  spec = spec_at(episodes(name)['L1'], 2)
  orig, g1, g2 = (spec.init_pose[KP + i, :2] for i in range(3))
  p = R.get(name).init_progress(spec)
  obj = start_state(spec)
  s, f, p0 = check(spec, obj, p, NO_FLAGS)
  assert not s and f == 0 and p0[R.P_STAGE] == 0       # resting on the original base is no goal yet
  assert check(spec, moved(obj, 0, g2), p, NO_FLAGS)[1] == F['wrong_order']
  s, f, p1 = check(spec, moved(obj, 0, g1 + 0.04), p, NO_FLAGS)
  assert f == 0 and p1[R.P_STAGE] == 0                 # 0.057 m off: not met
  s, f, p1 = check(spec, moved(obj, 0, g1 + 0.03), p, NO_FLAGS)
  assert not s and f == 0 and p1[R.P_STAGE] == 1
  assert check(spec, moved(obj, 0, orig), p1, NO_FLAGS)[1] == F['wrong_order']
  s, f, p2 = check(spec, moved(obj, 0, g2), p1, NO_FLAGS)
  assert not s and f == 0 and p2[R.P_STAGE] == 2
  assert [tuple(map(int, R.get(name).milestones(spec, q))) for q in (p0, p1, p2)] == [(0, 3), (1, 3), (2, 3)]
  s, f, _ = check(spec, moved(obj, 0, g1), p2, NO_FLAGS)
  assert not s and f == 0                              # back to an earlier goal is not a later one
  s, f, _ = check(spec, moved(obj, 0, orig), p2, NO_FLAGS)
  assert s and f == 0


def test_combo_rotation_checks():
  name = 'same_shape'
  task, check = R.get(name), _check(name)
  spec = spec_at(episodes(name)['L3-combo'], 5)
  assert spec.goal['combo']
  b = spec.init_pose[KP, :2]
  obj = moved(moved(start_state(spec), 0, b + jnp.array([0.0, 0.06])), 1, b - jnp.array([0.0, 0.06]))
  s, f, p = check(spec, obj, task.init_progress(spec), NO_FLAGS)
  assert not s and f == 0 and p[R.P_COMBO_STARTED] == 1  # main goal met; rotation still to do
  reached, total = map(int, task.milestones(spec, p))
  assert (reached, total) == (int(spec.goal['dragged'].sum()), reached + 1)   # the rotation is the last
  r = int(spec.goal['rot_obj'])
  y0, a = float(obj.yaw[r]), float(spec.goal['rot_angle'])
  period = 2 * np.pi / assets.SYMMETRY_ORDER[int(spec.shape[r])]
  for turn, ok in ((a, True), (a + np.deg2rad(12), True), (a + np.deg2rad(20), False), (0.0, False),
                   (a + period, True)):
    s, f, _ = check(spec, moved(obj, r, obj.pos[r, :2], y0 + turn), p, NO_FLAGS)
    assert bool(s) == ok and f == 0, (turn, ok)
  # rotated, but a dragged object was taken out again: no success
  s, _, _ = check(spec, moved(moved(obj, r, obj.pos[r, :2], y0 + a), 0, (0.3, -0.4)), p, NO_FLAGS)
  assert not s


def test_oracle_replans_and_subprompts():
  name = 'same_texture'
  task, cfg = R.get(name), config.env_config(name)
  spec = spec_at(episodes(name)['L1'], 4)
  oracle = jax.jit(task.oracle)
  sub = jax.jit(task.subprompt, static_argnums=3)
  obj, p = start_state(spec), task.init_progress(spec)
  assert prompts.to_string(*sub(spec, obj, p, cfg.subprompt_len)) == 'Put [img:obj0] into [img:obj6].'
  # another policy put object 1 where the oracle would have put object 0: it picks the other spot
  a0 = oracle(spec, obj, p)
  obj1 = moved(obj, 1, a0[3:5])
  assert prompts.to_string(*sub(spec, obj1, p, cfg.subprompt_len)) == 'Put [img:obj0] into [img:obj6].'
  a = oracle(spec, obj1, p)
  assert np.linalg.norm(np.asarray(a[3:5] - a0[3:5])) > 0.1
  obj2 = common.kinematic_pick_place(obj1, a, spec.active[:KP])
  assert task.check(spec, obj2, p, NO_FLAGS)[0]
  off = float(obj2.yaw[0] - spec.init_pose[KP, 2])
  assert abs((off + np.pi / 4) % (np.pi / 2) - np.pi / 4) < 1e-4   # aligned to the base mod 90 degrees
  # combo: after the main goal, the sub-prompt asks for the rotation; the main goal broken again,
  # the oracle repairs it first
  out = episodes(name)['L3-combo']
  spec = spec_at(out, 0)
  done = obj_state(out['obj_pos'][0, 2, :, :2], out['obj_yaw'][0, 2])
  s, f, p = task.check(spec, done, task.init_progress(spec), NO_FLAGS)
  assert not s and f == 0 and p[R.P_COMBO_STARTED] == 1
  want = f'Rotate [img:obj2] by {round(np.rad2deg(float(spec.goal["rot_angle"])))} degrees.'
  assert prompts.to_string(*sub(spec, done, p, cfg.subprompt_len)) == want
  a = oracle(spec, done, p)
  np.testing.assert_allclose(np.asarray(a[:2]), np.asarray(a[3:5]))   # turned in place
  broken = moved(done, 1, (0.3, -0.4))
  assert prompts.to_string(*sub(spec, broken, p, cfg.subprompt_len)) == 'Put [img:obj1] into [img:obj6].'


def test_the_oracle_breaks_group_ties_in_tie_order_and_shuffle_ties_draws_it():
  """same_texture / same_shape: the oracle moves the dragged object that goal['tie_order'] ranks first
  (slot order as sampled, so the benchmark's episodes stay the same), then the other; a rollout's
  shuffle_ties redraws that order per episode key, and only for order-free tasks."""
  from types import SimpleNamespace

  from flax import struct

  from envs import rollout
  mask = jnp.array([False, True, True, False])
  assert int(base.first_in_order(mask, jnp.arange(4))) == int(jnp.argmax(mask)) == 1
  assert int(base.first_in_order(mask, jnp.array([0, 3, 1, 2]))) == 2
  assert int(base.first_in_order(jnp.zeros(4, bool), jnp.array([3, 2, 1, 0]))) == 0
  for name in ('same_texture', 'same_shape'):
    task = R.get(name)
    spec = spec_at(episodes(name)['L1'], 0)
    np.testing.assert_array_equal(np.asarray(spec.goal['tie_order']), np.arange(KP))
    obj, p0 = start_state(spec), task.init_progress(spec)
    flipped = spec.replace(goal=dict(spec.goal, tie_order=jnp.array([1, 0] + list(range(2, KP)))))
    for s, first in ((spec, 0), (flipped, 1)):
      action = task.oracle(s, obj, p0)
      np.testing.assert_allclose(np.asarray(action[:2]), np.asarray(obj.pos[first, :2]), atol=1e-6)
      tokens, img_ref, mask = task.subprompt(s, obj, p0, 8)
      assert 1 + first in np.asarray(img_ref)[np.asarray(tokens == prompts.IMG)].tolist()
      # with the first one in the base, the other comes next
      b = s.init_pose[KP, :2]
      action = task.oracle(s, moved(obj, first, b), p0)
      np.testing.assert_allclose(np.asarray(action[:2]), np.asarray(obj.pos[1 - first, :2]), atol=1e-6)

  @struct.dataclass
  class Toy:
    spec: base.EpisodeSpec
  spec = spec_at(episodes('same_texture')['L1'], 0)
  keys = jax.random.split(jax.random.key(0), 64)
  orders = [np.asarray(rollout.shuffle_ties(SimpleNamespace(task=R.get('same_texture')), Toy(spec), k)
                       .spec.goal['tie_order']) for k in keys]
  assert all(sorted(o) == list(range(KP)) for o in orders)
  firsts = [int(o[0] > o[1]) for o in orders]   # slot 1 goes first
  assert 10 < sum(firsts) < 54, firsts
  np.testing.assert_array_equal(
      np.asarray(rollout.shuffle_ties(SimpleNamespace(task=R.get('same_texture')), Toy(spec), keys[0])
                 .spec.goal['tie_order']), orders[0])   # the same key, the same order
  kept = rollout.shuffle_ties(SimpleNamespace(task=R.get('pick_in_order_then_restore')), Toy(spec), keys[0])
  np.testing.assert_array_equal(np.asarray(kept.spec.goal['tie_order']), np.arange(KP))
