"""The physical scene of one task family: table, pickable slots, suction and spatula.

One MJCF per family (config.FAMILY_SLOTS): a table plane at z = 0, Kp free bodies that each collide as
one box (the collision proxy of assets.PICKABLE_HALF x PICKABLE_HEIGHT, or the sweep tasks' small cube),
and a non-colliding suction mocap body with one weld per pickable (the spatula push reuses these
welds, see primitives.push). Fixtures are not in the model: they are kinematic and drawn only.

Unused slots are parked in the air far off the table and pinned there after every physics step
(`pin_parked`), so they never touch anything and never feed energy into the active objects.

Everything that takes `data` is pure JAX, unbatched (vmap outside); the FamilyModel is static.
"""
from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs.tabletop import assets, config
from envs.tabletop.tasks.base import yaw_quat

# Collision bits: a geom pair collides iff (contype1 & conaffinity2) | (contype2 & conaffinity1).
# Pickables hit the table and each other; the tools collide with nothing.
_BIT_TABLE, _BIT_PICKABLE = 1, 2

# The spatula is not a body: a mocap plate only pushes by penetration, which in MJX kicked 0.03 m cubes
# into the air, and a welded free plate was no better. primitives.push carries the blocks the plate's
# face reaches with the suction's welds instead (see there). Nothing draws the tools, so no geometry
# is needed for it.
SPATULA_HALF_WIDTH = assets.SPATULA['width'] / 2

# Sliding friction (MuJoCo takes the larger of a pair's two). Object-table and object-object at 0.5:
# a pushed 0.03 m cube tips over when mu * push height > half side, so keep mu well below 1.
_FRICTION_OBJECT = 0.5
# Free-joint damping (N s/m and N m s/rad alike): negligible for translation, but it calms the
# rotation of the light 0.03 m cubes, which otherwise hop and tumble when the spatula meets them.
_DAMPING_OBJECT = 0.002

# Parking: unused slots hang at PARK_Z, spaced along -x, far from the workspace and from each other;
# the tools wait high above the workspace, out of reach of any object.
PARK_Z = 1.0
PARK_X0, PARK_DX = -1.0, -0.3
TOOL_PARK = np.array([0.5, 0.0, 2.0], np.float32)

# Broad-phase cap on box-box pairs handed to the narrow phase each step (nearest first, by bounding
# sphere). Pairs beyond the nearest few are far apart in every scene these tasks make; the cap roughly
# halves the cost of a step (mjx_facts.md).
_MAX_BOX_PAIRS = {'rearrange': 6, 'reasoning': 8, 'constraints': 8}


@dataclasses.dataclass(frozen=True, eq=False)
class FamilyModel:
  """Static description of one family's physics. Hashable by identity, so usable as a static arg."""
  family: str
  num_pickable: int
  mj_model: mujoco.MjModel
  mx: mjx.Model
  qpos_adr: np.ndarray      # i32 [Kp] start of each pickable's free-joint qpos (pos 3, quat 4)
  qvel_adr: np.ndarray      # i32 [Kp] start of its qvel (linear 3 world, angular 3 body)
  body_id: np.ndarray       # i32 [Kp]
  weld_eq: np.ndarray       # i32 [Kp] weld equality suction <-> pickable k
  suction_mocap: int
  half_extents: np.ndarray  # f32 [Kp, 3] proxy box half extents (x, y, z); body frame = bottom centre
  park_qpos: np.ndarray     # f32 [nq] every slot parked (the qpos of an all-inactive scene)
  timestep: float


def proxy_half_extents(family: str) -> tuple[float, float, float]:
  if family == 'constraints':
    h = assets.SMALL_BLOCK_SIDE / 2
    return (h, h, h)
  return (assets.PICKABLE_HALF, assets.PICKABLE_HALF, assets.PICKABLE_HEIGHT / 2)


def park_position(k: int) -> np.ndarray:
  return np.array([PARK_X0 + PARK_DX * k, 0.0, PARK_Z], np.float32)


def family_mjcf(family: str, physics_cfg) -> str:
  """MJCF text of a family's scene."""
  kp = config.FAMILY_SLOTS[family]['pickable']
  hx, hy, hz = proxy_half_extents(family)
  p = physics_cfg
  bodies, welds = [], []
  for k in range(kp):
    x, y, z = park_position(k)
    bodies.append(
        f'<body name="obj{k}" pos="{x} {y} {z}">'
        f'<joint type="free" name="obj{k}" damping="{_DAMPING_OBJECT}"/>'
        f'<geom name="obj{k}" type="box" size="{hx} {hy} {hz}" pos="0 0 {hz}" '
        f'contype="{_BIT_PICKABLE}" conaffinity="{_BIT_PICKABLE}" density="1000" '
        f'friction="{_FRICTION_OBJECT} 0.005 0.0001"/></body>')
    welds.append(f'<weld name="suck{k}" body1="suction" body2="obj{k}" active="false"/>')
  tp = ' '.join(str(float(v)) for v in TOOL_PARK)
  return f"""
<mujoco model="tabletop_{family}">
  <option timestep="{p.timestep}" iterations="{p.iterations}" ls_iterations="{p.ls_iterations}"
          integrator="implicitfast" cone="pyramidal" jacobian="dense"/>
  <custom><numeric name="max_geom_pairs" data="{_MAX_BOX_PAIRS[family]}"/></custom>
  <default><geom condim="3" solref="0.02 1"/></default>
  <asset><material name="plain" rgba="0.8 0.8 0.8 1"/></asset>
  <worldbody>
    <geom name="table" type="plane" size="2 2 0.1" material="plain" friction="{_FRICTION_OBJECT} 0.005 0.0001"
          contype="{_BIT_TABLE}" conaffinity="{_BIT_PICKABLE}"/>
    {''.join(bodies)}
    <body name="suction" mocap="true" pos="{tp}">
      <geom name="suction" type="sphere" size="0.01" contype="0" conaffinity="0" material="plain"/>
    </body>
  </worldbody>
  <equality>{''.join(welds)}</equality>
</mujoco>
"""


def build_family_model(family: str, cfg) -> FamilyModel:
  """Compiles the family's MJCF and moves it to the device. cfg: the env config (uses cfg.physics)."""
  if family not in config.FAMILY_SLOTS:
    raise ValueError(f'family must be one of {tuple(config.FAMILY_SLOTS)}, got {family!r}')
  physics_cfg = cfg.physics if hasattr(cfg, 'physics') else cfg
  mj = mujoco.MjModel.from_xml_string(family_mjcf(family, physics_cfg))
  kp = config.FAMILY_SLOTS[family]['pickable']
  name = lambda obj, n: mujoco.mj_name2id(mj, obj, n)
  body_id = np.array([name(mujoco.mjtObj.mjOBJ_BODY, f'obj{k}') for k in range(kp)], np.int32)
  jnt_id = np.array([name(mujoco.mjtObj.mjOBJ_JOINT, f'obj{k}') for k in range(kp)], np.int32)
  weld_eq = np.array([name(mujoco.mjtObj.mjOBJ_EQUALITY, f'suck{k}') for k in range(kp)], np.int32)
  mocap = lambda n: int(mj.body_mocapid[name(mujoco.mjtObj.mjOBJ_BODY, n)])
  park_qpos = np.array(mj.qpos0, np.float32)  # bodies start at their parking spot, identity quat
  return FamilyModel(
      family=family, num_pickable=kp, mj_model=mj, mx=mjx.put_model(mj),
      qpos_adr=mj.jnt_qposadr[jnt_id].astype(np.int32),
      qvel_adr=mj.jnt_dofadr[jnt_id].astype(np.int32),
      body_id=body_id, weld_eq=weld_eq,
      suction_mocap=mocap('suction'),
      half_extents=np.tile(np.array(proxy_half_extents(family), np.float32), (kp, 1)),
      park_qpos=park_qpos, timestep=float(physics_cfg.timestep))


def make_data(fm: FamilyModel) -> mjx.Data:
  """A fresh mjx.Data with every slot parked."""
  return mjx.make_data(fm.mx)


def _qpos_index(fm: FamilyModel, width: int) -> np.ndarray:
  """i32 [Kp, width] qpos indices of each pickable's first `width` free-joint coordinates."""
  return fm.qpos_adr[:, None] + np.arange(width)[None, :]


def _qvel_index(fm: FamilyModel) -> np.ndarray:
  return fm.qvel_adr[:, None] + np.arange(6)[None, :]


def park_tools(fm: FamilyModel, data: mjx.Data) -> mjx.Data:
  """The suction back to its parking spot; every weld off."""
  park = jnp.asarray(TOOL_PARK)
  ident = jnp.array([1.0, 0, 0, 0])
  mocap_pos = data.mocap_pos.at[fm.suction_mocap].set(park)
  mocap_quat = data.mocap_quat.at[fm.suction_mocap].set(ident)
  return data.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat,
                      eq_active=jnp.zeros_like(data.eq_active))


def pin_parked(fm: FamilyModel, data: mjx.Data, active: jax.Array) -> mjx.Data:
  """Inactive slots back to their exact parking pose at rest (called after every physics step)."""
  qi, vi = _qpos_index(fm, 7), _qvel_index(fm)
  park = jnp.asarray(fm.park_qpos)[qi]
  qpos = data.qpos.at[qi].set(jnp.where(active[:, None], data.qpos[qi], park))
  qvel = data.qvel.at[vi].set(jnp.where(active[:, None], data.qvel[vi], 0.0))
  return data.replace(qpos=qpos, qvel=qvel)


def set_poses(fm: FamilyModel, data: mjx.Data, pose: jax.Array, active: jax.Array) -> mjx.Data:
  """Active pickables resting upright on the table at pose [Kp, 3] (x, y, yaw), zero velocity.

  Inactive slots are parked, the tools parked, every weld off.
  """
  chex.assert_shape(pose, (fm.num_pickable, 3))
  chex.assert_shape(active, (fm.num_pickable,))
  pose = jnp.asarray(pose, jnp.float32)
  pos = jnp.concatenate([pose[:, :2], jnp.zeros_like(pose[:, :1])], -1)
  q7 = jnp.concatenate([pos, yaw_quat(pose[:, 2])], -1)
  qpos = data.qpos.at[_qpos_index(fm, 7)].set(q7.astype(data.qpos.dtype))
  data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel),
                      qacc_warmstart=jnp.zeros_like(data.qacc_warmstart))
  # Derived fields (xpos, contacts, ...) are left stale on purpose: the next mjx.step recomputes them
  # from qpos first, and read_state reads qpos.
  return pin_parked(fm, park_tools(fm, data), active)


def read_state(fm: FamilyModel, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
  """(pos f32 [Kp, 3] bottom centres, quat f32 [Kp, 4] wxyz), read from qpos (current, not lagged)."""
  q = data.qpos[_qpos_index(fm, 7)]
  return q[:, :3], q[:, 3:7]


def point_speeds(fm: FamilyModel, data: mjx.Data) -> jax.Array:
  """f32 [Kp] an upper bound on the speed of any point of each proxy box: |v| + |w| * r."""
  qv = data.qvel[_qvel_index(fm)]
  # The free joint's linear velocity is that of the body origin (the bottom centre); the farthest
  # point of the box from it is a top corner.
  radius = jnp.asarray(np.linalg.norm(fm.half_extents * np.array([1, 1, 2]), axis=-1))
  return jnp.linalg.norm(qv[:, :3], axis=-1) + jnp.linalg.norm(qv[:, 3:], axis=-1) * radius


def max_speed(fm: FamilyModel, data: mjx.Data, active: jax.Array) -> jax.Array:
  """f32 [] the fastest active object's point-speed bound (0 when none is active)."""
  return jnp.max(jnp.where(active, point_speeds(fm, data), 0.0))
