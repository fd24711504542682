"""How often the train split's oracle turns an object in place (pick and place within 5 cm), and by how much:
the L3-combo rotate asks for a turn in place of 15..180 degrees."""
import json, sys, numpy as np, jax
from envs import rollout
from envs.tabletop.tasks.base import wrap_angle
from envs.tabletop import config as envcfg, env as envlib
TASKS = ('rearrange', 'rearrange_then_restore', 'same_texture', 'same_shape', 'manipulate_old_neighbor',
         'pick_in_order_then_restore')
out = {}
for task in TASKS:
  env = envlib.make_env(task, 'L1', envcfg.env_config(task, 'L1'))
  keys = rollout.episode_keys(task, 'L1', 'train', 0, 0, 64)
  c = jax.tree.map(np.asarray, rollout.make_rollout_fn(env)(keys))
  a = c['actions'][c['action_valid']]
  travel = np.linalg.norm(a[:, 3:5] - a[:, 0:2], axis=1)
  turn = np.abs(np.asarray(wrap_angle(a[:, 5] - a[:, 2])))
  inplace = travel < 0.05
  r = dict(actions=int(len(a)), in_place=int(inplace.sum()),
           turn_deg_ge15=int((turn >= np.deg2rad(15)).sum()),
           turn_deg_ge15_in_place=int(((turn >= np.deg2rad(15)) & inplace).sum()),
           turn_deg_percentiles_50_90_max=[round(float(np.rad2deg(np.percentile(turn, q))), 1) for q in (50, 90, 100)],
           travel_m_min=round(float(travel.min()), 3))
  out[task] = r
  print(task, r, flush=True)
json.dump(out, open(sys.argv[1], 'w'), indent=1)
