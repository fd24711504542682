"""Batched oracle rollouts on device: keyframe chains, change masks, sub-prompts.

`make_rollout_fn(env)` returns one jitted function keys [B] -> chain dict (docs/data_format.md lists
every field). The batch is sharded along its first axis over a Mesh of all visible devices, so the same
call runs unchanged on one CPU, one GPU or many.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from envs.tabletop import env as envlib
from envs.tabletop.tasks import base

# An object counts as moved between keyframes when it travelled or turned this much.
MOVED_DIST = 2e-3
MOVED_YAW = np.deg2rad(2.0)


def moved_slots(pos_a, yaw_a, pos_b, yaw_b, active):
  """bool [Kp]: pickables that moved between two keyframes."""
  dist = jnp.linalg.norm(pos_b - pos_a, axis=-1)
  turn = jnp.abs(base.wrap_angle(yaw_b - yaw_a))
  return active & ((dist > MOVED_DIST) | (turn > MOVED_YAW))


def change_mask(ids_a, ids_b, moved):
  """bool [V, H, W]: pixels showing a moved object in either frame (from object ids, not RGB)."""
  moved_ids = jnp.concatenate([jnp.zeros((1,), bool), moved])  # id 0 = background never moves
  lut = jnp.zeros((256,), bool).at[: moved_ids.shape[0]].set(moved_ids)
  return lut[ids_a.astype(jnp.int32)] | lut[ids_b.astype(jnp.int32)]


def _with_unfinished(final):
  """The failure code, with an episode still going after the oracle's N steps counted as unfinished
  (so every episode is a success or has a reason)."""
  f = final.info['failure']
  stuck = ~final.info['success'] & (f == 0) & ~final.done
  return jnp.where(stuck, base.FAILURE_INDEX['oracle_unfinished'], f).astype(f.dtype)


def _oracle_scan(env: envlib.TabletopEnv, state0):
  """(final state, per-step outputs [N, ...]) of N oracle steps from state0 (unbatched)."""
  n = env.max_oracle_steps
  kp = env.num_pickable
  ls = env.cfg.subprompt_len

  def body(state, _):
    obj = env.obj_state(state)
    action = env.task.oracle(state.spec, obj, state.progress)
    sub = env.task.subprompt(state.spec, obj, state.progress, ls)
    new = env.step(state, action)
    new_obj = env.obj_state(new)
    valid = ~state.done
    moved = moved_slots(obj.pos, obj.yaw, new_obj.pos, new_obj.yaw, state.spec.active[:kp]) & valid
    out = {
        'frames': new.obs['rgb'], 'frame_ids': new.obs['ids'],
        'actions': jnp.where(valid, action, 0.0), 'action_valid': valid,
        'change_mask': change_mask(state.obs['ids'], new.obs['ids'], moved),
        'moved': moved,
        'sub_tokens': sub[0], 'sub_img_ref': sub[1], 'sub_mask': sub[2] & valid,
        'obj_pos': new_obj.pos, 'obj_yaw': new_obj.yaw,
        'unsettled': new.info['unsettled'] & valid,
        'clipped': new.info['clipped'] & valid,
    }
    return new, out

  return jax.lax.scan(body, state0, None, length=n)


def planned_subprompts(env: envlib.TabletopEnv, state0):
  """(tokens, img_ref, mask) [N, L]: the sub-prompts of the oracle's own episode from state0 (unbatched),
  step k's in row k, mask all False once the oracle is done. A decomposition made in advance, as the
  paper's SuSIE + sub-prompts row has it (its Sec. 4.3-4.4); task.subprompt instead re-plans from the
  state at hand."""
  _, seq = _oracle_scan(env, state0)
  return seq['sub_tokens'], seq['sub_img_ref'], seq['sub_mask']


# Folded into an episode's key for its shuffled tie order: the episode's own draws stay as they are.
TIE_SALT = 0x7135


def shuffle_ties(env: envlib.TabletopEnv, state, key):
  """The state with the oracle's tie order (goal['tie_order']) a random permutation drawn from `key`,
  where the task is order free (base.Task.order_free); otherwise unchanged. Why: the oracle breaks ties
  between equally valid objects by slot order, so a learned step selector trained on its episodes
  sees the same object first every time, and with a set-valued target (selector.allowed_first_objects)
  "always name the last one" would be right on every training step; shuffled episodes show every order."""
  goal = state.spec.goal
  if not env.task.order_free or 'tie_order' not in goal:
    return state
  order = jax.random.permutation(jax.random.fold_in(key, TIE_SALT), goal['tie_order'].shape[0])
  return state.replace(spec=state.spec.replace(goal=dict(goal, tie_order=order.astype(jnp.int32))))


def episode_rollout(env: envlib.TabletopEnv, key, shuffled_ties: bool = False):
  """One oracle episode (unbatched): reset, then N oracle steps in a scan; shuffled_ties: the oracle
  breaks ties in a random order (shuffle_ties), not the benchmark's."""
  state0 = env.reset(key)
  if shuffled_ties:
    state0 = shuffle_ties(env, state0, key)
  final, seq = _oracle_scan(env, state0)
  obj0 = env.obj_state(state0)
  first = lambda x: x[None]
  chain = {
      'frames': jnp.concatenate([first(state0.obs['rgb']), seq['frames']], 0),
      'frame_ids': jnp.concatenate([first(state0.obs['ids']), seq['frame_ids']], 0),
      'frame_valid': jnp.concatenate([jnp.ones((1,), bool), seq['action_valid']], 0),
      'actions': seq['actions'], 'action_valid': seq['action_valid'],
      'change_mask': seq['change_mask'], 'moved': seq['moved'],
      'sub_tokens': seq['sub_tokens'], 'sub_img_ref': seq['sub_img_ref'], 'sub_mask': seq['sub_mask'],
      'obj_pos': jnp.concatenate([first(obj0.pos), seq['obj_pos']], 0),
      'obj_yaw': jnp.concatenate([first(obj0.yaw), seq['obj_yaw']], 0),
      'unsettled': seq['unsettled'], 'clipped': seq['clipped'],
      'prompt_tokens': state0.spec.prompt_tokens, 'prompt_img_ref': state0.spec.prompt_img_ref,
      'prompt_mask': state0.spec.prompt_mask,
      'bank_images': state0.bank_images, 'bank_mask': state0.bank_mask,
      'shape': state0.spec.shape, 'texture': state0.spec.texture, 'active': state0.spec.active,
      'init_pose': state0.spec.init_pose,
      'success': final.info['success'], 'failure': _with_unfinished(final),
      'num_steps': final.info['steps'],
      'sampling_failed': state0.spec.sampling_failed, 'sampling_tries': state0.spec.sampling_tries,
  }
  return chain


ORACLE_STAT_FIELDS = ('success', 'failure', 'sampling_failed', 'unsettled', 'action_valid', 'num_steps',
                      'clipped')


def oracle_stats(chains: dict) -> dict:
  """Oracle outcome counts of rollout chains (numpy or device arrays with these fields, leading axis E):
  every episode counts, failures tallied by reason; unsettled = keyframes taken while an object moved
  faster than the settle speed."""
  from envs.tabletop.tasks import base
  a = {k: np.asarray(chains[k]) for k in ORACLE_STAT_FIELDS}
  n = int(a['success'].shape[0])
  keyframes = int(a['action_valid'].sum())
  return {
      'episodes': n, 'oracle_successes': int(a['success'].sum()),
      'oracle_success_rate': float(a['success'].mean()) if n else 0.0,
      'failures': {base.FAILURES[int(f)]: int((a['failure'] == f).sum()) for f in np.unique(a['failure']) if f},
      'sampling_failed': int(a['sampling_failed'].sum()),
      'unsettled_keyframes': int(a['unsettled'].sum()), 'keyframes': keyframes,
      'unsettled_fraction': float(a['unsettled'].sum() / max(keyframes, 1)),
      'clipped_actions': int(a['clipped'].sum()),
      'mean_oracle_steps': float(a['num_steps'].mean()) if n else 0.0,
  }


def merge_oracle_stats(parts) -> dict:
  """Sum of oracle_stats dicts (rates recomputed)."""
  out = {'episodes': 0, 'oracle_successes': 0, 'failures': {}, 'sampling_failed': 0, 'unsettled_keyframes': 0,
         'keyframes': 0, 'clipped_actions': 0, 'steps_total': 0.0}
  for p in parts:
    for k in ('episodes', 'oracle_successes', 'sampling_failed', 'unsettled_keyframes', 'keyframes',
              'clipped_actions'):
      out[k] += p[k]
    out['steps_total'] += p['mean_oracle_steps'] * p['episodes']
    for f, v in p['failures'].items():
      out['failures'][f] = out['failures'].get(f, 0) + v
  n = max(out['episodes'], 1)
  out['oracle_success_rate'] = out['oracle_successes'] / n
  out['unsettled_fraction'] = out['unsettled_keyframes'] / max(out['keyframes'], 1)
  out['mean_oracle_steps'] = out.pop('steps_total') / n
  return out


def device_mesh() -> Mesh:
  return Mesh(np.array(jax.devices()), ('data',))


def episode_keys(task: str, level: str, split: str, seed: int, start: int, count: int):
  idx = jnp.arange(start, start + count)
  return jax.vmap(lambda i: envlib.episode_key(task, level, split, seed, i))(idx)


def make_rollout_fn(env: envlib.TabletopEnv, mesh: Mesh | None = None, shuffled_ties: bool = False):
  """jitted keys [B] -> chain dict with leading axis B, sharded over `mesh` (default: all devices);
  shuffled_ties: see episode_rollout (training data for a step selector only)."""
  mesh = mesh or device_mesh()
  sharding = NamedSharding(mesh, P('data'))
  batched = jax.vmap(functools.partial(episode_rollout, env, shuffled_ties=shuffled_ties))
  jitted = jax.jit(batched, in_shardings=sharding, out_shardings=sharding)

  def place(keys):
    b = keys.shape[0]
    if b % mesh.size:
      raise ValueError(f'batch {b} must be a multiple of the device count {mesh.size}')
    return jax.device_put(keys, sharding)

  def run(keys):
    return jitted(place(keys))

  # run.compile(keys) -> an executable for keys of that shape, called as exe(run.place(keys)); lets a
  # caller compile several tasks' rollouts in parallel threads (XLA compiles outside the GIL).
  run.lower = lambda keys: jitted.lower(place(keys))
  run.compile = lambda keys: run.lower(keys).compile()
  run.place = place
  return run


def compile_in_parallel(runs: dict, keys: dict) -> dict:
  """{name: executable} of each make_rollout_fn run at the shape of keys[name]. Tracing runs in this
  thread, one run after the other (JAX does not promise that concurrent tracing is safe); XLA's
  compiles, most of the time and outside the GIL, run in parallel threads, so several tasks' rollouts
  cost about one compile where there are as many cores. Call an executable as
  exe(runs[name].place(keys))."""
  from concurrent.futures import ThreadPoolExecutor
  lowered = {name: runs[name].lower(keys[name]) for name in runs}
  with ThreadPoolExecutor(max_workers=max(1, len(runs))) as pool:
    futures = {name: pool.submit(lowered[name].compile) for name in runs}
    return {name: f.result() for name, f in futures.items()}
