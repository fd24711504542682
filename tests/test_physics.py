"""MJX scene and the two primitives: suction pick-place and spatula push.

Compiles three functions in all (batched pick-place, single pick-place, batched push) and checks every
behaviour on rows of those batches, to stay inside the CI time budget.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import config, primitives, scene
from envs.tabletop.tasks.base import quat_yaw, wrap_angle

LIFT_Z = 0.1


def _monitor(pos, quat):
  del quat
  in_workspace = pos[:, 0] > 0.0        # parked slots wait at negative x
  return jnp.stack([jnp.any(in_workspace & (pos[:, 2] > LIFT_Z)), jnp.any(~jnp.isfinite(pos))])


# Rearrange family, 4 slots. Rows of one batch, one scenario each.
R_POSE = np.array([
    [[0.40, -0.20, 0.3], [0.60, 0.25, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],    # carry
    [[0.40, -0.20, 0.3], [0.60, 0.25, 0.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],    # stack 0 on 1
    [[0.40, -0.20, 0.3], [0.60, 0.25, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],    # nothing under
    [[0.40, -0.20, 0.3], [0.55, -0.10, 0.0], [0.55, -0.1, 0.0], [0.0, 0.0, 0.0]],  # inactive at goal
    [[0.70, 0.40, -1.0], [0.30, -0.40, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]],   # wild yaws
], np.float32)
R_ACTIVE = np.array([
    [1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 0]], bool)
R_ACTION = np.array([
    [0.40, -0.20, 0.1, 0.55, -0.10, 0.9],
    [0.40, -0.20, 0.0, 0.60, 0.25, 0.0],
    [0.70, -0.40, 0.0, 0.30, 0.40, 1.0],
    [0.40, -0.20, 0.0, 0.55, -0.10, 0.0],
    [0.71, 0.41, -50.0, 0.5, 0.0, 80.0],
], np.float32)


@pytest.fixture(scope='module')
def rearrange():
  cfg = config.env_config('rearrange')
  fm = scene.build_family_model('rearrange', cfg)

  def one(pose, active, action):
    d = scene.set_poses(fm, scene.make_data(fm), pose, active)
    d, info = primitives.pick_place(fm, d, action, active, _monitor, cfg)
    pos, quat = scene.read_state(fm, d)
    return pos, quat, info, d.qvel

  batched = jax.jit(jax.vmap(one))
  out = batched(jnp.asarray(R_POSE), jnp.asarray(R_ACTIVE), jnp.asarray(R_ACTION))
  again = batched(jnp.asarray(R_POSE), jnp.asarray(R_ACTIVE), jnp.asarray(R_ACTION))
  single = jax.jit(one)(jnp.asarray(R_POSE[0]), jnp.asarray(R_ACTIVE[0]), jnp.asarray(R_ACTION[0]))
  return fm, cfg, out, again, single


def _yaw_change(quat_after, yaw_before):
  return float(wrap_angle(quat_yaw(quat_after) - yaw_before))


def test_suction_carries_and_releases_where_told(rearrange):
  _, _, (pos, quat, info, _), _, _ = rearrange
  assert int(info.grasped[0]) == 0
  np.testing.assert_allclose(pos[0, 0, :2], R_ACTION[0, 3:5], atol=0.01)
  assert abs(float(pos[0, 0, 2])) < 3e-3
  want = float(wrap_angle(R_ACTION[0, 5] - R_ACTION[0, 2]))
  assert abs(_yaw_change(quat[0, 0], R_POSE[0, 0, 2]) - want) < np.deg2rad(3)
  # the other object was not touched
  np.testing.assert_allclose(pos[0, 1, :2], R_POSE[0, 1, :2], atol=2e-3)
  assert not bool(info.unsettled[0])


def test_stacking_height(rearrange):
  _, _, (pos, quat, info, _), _, _ = rearrange
  assert int(info.grasped[1]) == 0
  np.testing.assert_allclose(pos[1, 0, :2], R_POSE[1, 1, :2], atol=0.01)
  assert abs(float(pos[1, 0, 2]) - 0.04) < 3e-3        # on top of the 0.04 m proxy below
  assert abs(float(pos[1, 1, 2])) < 3e-3               # the one below stays on the table
  assert not bool(info.unsettled[1])


def test_nothing_grasped_when_nothing_under_suction(rearrange):
  _, _, (pos, _, info, _), _, _ = rearrange
  assert int(info.grasped[2]) == -1
  np.testing.assert_allclose(pos[2, :2, :2], R_POSE[2, :2, :2], atol=1e-3)
  assert not bool(info.flags[2, 0])


def test_parked_slots_stay_parked_and_do_not_disturb(rearrange):
  fm, _, (pos, quat, info, qvel), _, _ = rearrange
  park = fm.park_qpos[fm.qpos_adr[:, None] + np.arange(7)]
  for k in (1, 2, 3):      # slots 1 and 2 were given poses at the place point, but are inactive
    np.testing.assert_array_equal(np.asarray(pos[3, k]), park[k, :3])
    np.testing.assert_array_equal(np.asarray(quat[3, k]), park[k, 3:])
  # the carried object lands on the table, not on a parked slot's nominal pose
  np.testing.assert_allclose(pos[3, 0, :2], R_ACTION[3, 3:5], atol=0.01)
  assert abs(float(pos[3, 0, 2])) < 3e-3
  assert np.all(np.asarray(qvel[3, 6:]) == 0)


def test_finite_for_wild_actions(rearrange):
  _, _, (pos, quat, info, qvel), _, _ = rearrange
  assert np.isfinite(np.asarray(pos)).all() and np.isfinite(np.asarray(quat)).all()
  assert np.isfinite(np.asarray(qvel)).all()
  assert not np.asarray(info.flags[:, 1]).any()


def test_monitor_runs_every_step(rearrange):
  _, _, (pos, _, info, _), _, _ = rearrange
  # the lift takes the object above LIFT_Z, though at the keyframe it is back on the table
  assert bool(info.flags[0, 0]) and float(pos[0, 0, 2]) < 0.01
  assert int(info.steps[0]) == 100


def test_deterministic_and_vmap_matches_single(rearrange):
  _, _, out, again, single = rearrange
  for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(again)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  s_pos, s_quat, s_info, _ = single
  b_pos, b_quat, b_info, _ = jax.tree.map(lambda x: x[0], out)
  # batching changes float rounding, so states agree to well under a millimetre, speeds to well under
  # the settle threshold, and every discrete outcome exactly
  np.testing.assert_allclose(s_pos, b_pos, atol=2e-4)
  np.testing.assert_allclose(s_quat, b_quat, atol=1e-3)
  assert float(s_info.max_speed) < 1e-3 and float(b_info.max_speed) < 1e-3
  for f in ('grasped', 'flags', 'unsettled', 'steps'):
    np.testing.assert_array_equal(getattr(s_info, f), getattr(b_info, f))


def test_set_poses_and_max_speed(rearrange):
  fm, _, _, _, _ = rearrange
  pose = jnp.asarray(R_POSE[0])
  active = jnp.asarray(R_ACTIVE[0])
  d = scene.set_poses(fm, scene.make_data(fm), pose, active)
  pos, quat = scene.read_state(fm, d)
  np.testing.assert_allclose(pos[:2, :2], R_POSE[0, :2, :2], atol=1e-6)
  np.testing.assert_allclose(quat_yaw(quat[:2]), R_POSE[0, :2, 2], atol=1e-5)
  assert float(scene.max_speed(fm, d, active)) == 0.0
  fast = d.replace(qvel=d.qvel.at[0].set(1.0))
  assert abs(float(scene.max_speed(fm, fast, active)) - 1.0) < 1e-6
  assert float(scene.max_speed(fm, fast, jnp.array([False, True, False, False]))) == 0.0


# Constraints family: 0.03 m blocks pushed by the spatula.
C_POSE = np.zeros((2, 6, 3), np.float32)
C_POSE[0, 0] = [0.40, 0.00, np.arctan2(0.1, 0.2)]   # face-on to the plate
C_POSE[0, 1] = [0.40, 0.30, 0.0]
C_POSE[1, 0] = [0.60, -0.20, 0.0]
C_ACTIVE = np.zeros((2, 6), bool)
C_ACTIVE[0, :2] = True
C_ACTIVE[1, 0] = True
C_ACTION = np.array([[0.40, 0.00, 0.0, 0.60, 0.10, 0.0],
                     [0.45, 0.20, 0.0, 0.30, 0.35, 0.0]], np.float32)   # misses the block


@pytest.fixture(scope='module')
def constraints():
  cfg = config.env_config('sweep_without_exceeding')
  fm = scene.build_family_model('constraints', cfg)

  def one(pose, active, action):
    d = scene.set_poses(fm, scene.make_data(fm), pose, active)
    d, info = primitives.push(fm, d, action, active, _monitor, cfg)
    return scene.read_state(fm, d), info

  return jax.jit(jax.vmap(one))(jnp.asarray(C_POSE), jnp.asarray(C_ACTIVE), jnp.asarray(C_ACTION))


def test_push_moves_block_to_spatula_stop(constraints):
  (pos, _), info = constraints
  p0, p1 = C_ACTION[0, :2], C_ACTION[0, 3:5]
  d = (p1 - p0) / np.linalg.norm(p1 - p0)
  # the plate's face stops PUSH_SHORT short of pose1; the block's centre is half a side further on
  want = p1 - (primitives.PUSH_SHORT - 0.015) * d
  got = np.asarray(pos[0, 0, :2])
  assert abs(np.dot(got - want, d)) < 0.006
  assert abs(np.cross(d, got - p0)) < 0.005            # carried straight along the push line
  assert abs(float(pos[0, 0, 2])) < 3e-3
  np.testing.assert_allclose(pos[0, 1, :2], C_POSE[0, 1, :2], atol=1e-3)   # off the line: untouched
  assert int(info.grasped[0]) == -1 and not np.asarray(info.unsettled).any()


def test_push_that_misses_moves_nothing(constraints):
  (pos, _), _ = constraints
  np.testing.assert_allclose(pos[1, 0, :2], C_POSE[1, 0, :2], atol=1e-3)
