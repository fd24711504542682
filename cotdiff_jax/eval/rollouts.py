"""Batched closed-loop evaluation episodes -> per-episode record arrays (numpy).

`run_episodes(loop, params, task, level, seed, episodes, batch)` plays episodes
env.episode_key(task, level, 'eval', seed, i), i < episodes, in batches of `batch` (the last batch is
padded with repeats of its final key, which are dropped). Every batch steps in lockstep up to the
task's step limit, stopping early once all of its episodes are done; steps after an episode ended are
recorded as invalid with the last observation repeated, so records do not depend on the batching.

Returned arrays (leading axis = episodes, T = env.step_limit) are those of docs/evaluation.md, plus
'plan_seconds' (wall time of each timed plan call, compile excluded) and 'prepare_seconds' (the
once-per-episode encoding of x_0 and the prompt, loop.prepare) in the timing dict.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax import planner as planner_lib
from envs import rollout

SPLIT = 'eval'
_PLAN_SALT = 0x5EED
# The stall test lives with the closed loop, which a memory selector's update needs it in (planner.stalled).
STALL_LEVEL, STALL_PIXELS, stalled = planner_lib.STALL_LEVEL, planner_lib.STALL_PIXELS, planner_lib.stalled
RETRY_MEMORY = 4   # tried primitives remembered per stall streak (the retry avoids all of them)


def eval_keys(task: str, level: str, seed: int, start: int, count: int):
  return rollout.episode_keys(task, level, SPLIT, seed, start, count)


def _step_keys(keys, t):
  return jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, _PLAN_SALT), t))(keys)


def empty_tried(b: int, memory: int = RETRY_MEMORY):
  """No primitive tried yet: (pick_xy f32 [B, M, 2], place_xy f32 [B, M, 2], mask bool [B, M])."""
  return (np.zeros((b, memory, 2), np.float32), np.zeros((b, memory, 2), np.float32),
          np.zeros((b, memory), bool))


def update_tried(tried, action, stall):
  """The tried primitives after a step: a stalled step's (pick, place) xy join them (the oldest dropped
  once M are kept); a step that changed the scene forgets them all, since the next decode sees new
  observations."""
  pick, place, mask = tried
  push = lambda old, new: np.concatenate([old[:, 1:], new[:, None]], 1)
  s = stall[:, None]
  pick = np.where(s[..., None], push(pick, action[:, 0:2]), 0.0).astype(np.float32)
  place = np.where(s[..., None], push(place, action[:, 3:5]), 0.0).astype(np.float32)
  mask = np.where(s, push(mask, np.ones(stall.shape, bool)), False)
  return pick, place, mask


def run_batch(loop: planner_lib.ClosedLoop, params, keys, record_images: bool = True, timing=None):
  """One batch of episodes (keys [B]) -> dict of numpy arrays with leading axis B."""
  env = loop.env
  T = env.step_limit
  states = loop.reset(keys)
  x0 = states.obs['rgb']
  kp = env.num_pickable
  active = np.asarray(states.spec.active[:, :kp])
  obs = [np.asarray(x0)]
  subgoals, actions, valid, clipped, refused, reach, retried, subs = [], [], [], [], [], [], [], []
  tried = empty_tried(keys.shape[0])
  positions = [np.asarray(loop.obj_pos(states))]
  reached, total = map(np.asarray, loop.milestones(states))
  milestones = [reached]
  t0 = time.perf_counter()
  context = loop.prepare(params, states, x0)
  if context is not None:
    jax.block_until_ready(context)
    if timing is not None:
      timing.setdefault('prepare_seconds', []).append(time.perf_counter() - t0)
  for t in range(T):
    done = np.asarray(states.done)
    if done.all():
      break
    pos_before = loop.obj_pos(states)
    t0 = time.perf_counter()
    plan = loop.plan(params, states, x0, _step_keys(keys, t), context,
                     avoid=tuple(map(jnp.asarray, tried)) if loop.retry_radius > 0 else None)
    jax.block_until_ready(plan['action'])
    context = plan.get('context', context)   # a method that carries state to the next step
    if timing is not None:
      timing.setdefault('plan_seconds', []).append(time.perf_counter() - t0)
    states = loop.step(states, plan['action'])
    pos_after = loop.obj_pos(states)
    if timing is not None:
      timing.setdefault('iter_seconds', []).append(time.perf_counter() - t0)
    positions.append(np.asarray(pos_after))
    milestones.append(np.asarray(loop.milestones(states)[0]))
    live = ~done
    valid.append(live)
    action, frame = np.asarray(plan['action']), np.asarray(states.obs['rgb'])
    retried.append(tried[2].any(-1) & live)   # stays empty, so False, when the retry is off
    if loop.retry_radius > 0:
      tried = update_tried(tried, action, stalled(obs[-1], frame))
    actions.append(np.where(live[:, None], action, 0.0))
    subgoals.append(np.asarray(plan['subgoal']))
    if 'subprompt' in plan:
      subs.append(tuple(np.asarray(x) for x in plan['subprompt']))
    clipped.append(np.asarray(states.info['clipped']) & live)
    refused.append(np.asarray(states.info['refused']) & live)
    if bool(plan['has_target']):
      err = planner_lib.reach_error(pos_before, pos_after, plan['target_pos'], jnp.asarray(active))
      reach.append(np.where(live, np.asarray(err), np.nan))
    else:
      reach.append(np.full(live.shape, np.nan, np.float32))
    obs.append(frame)
  b = keys.shape[0]
  n = len(valid)
  pad = T - n
  img_shape = x0.shape[1:]
  stack = lambda xs, shape, dtype: (np.stack(xs, 1) if xs else np.zeros((b, 0) + shape, dtype))
  out = {
      'valid': np.concatenate([stack(valid, (), bool), np.zeros((b, pad), bool)], 1),
      'actions': np.concatenate([stack(actions, (6,), np.float32), np.zeros((b, pad, 6), np.float32)], 1),
      'clipped': np.concatenate([stack(clipped, (), bool), np.zeros((b, pad), bool)], 1),
      'refused': np.concatenate([stack(refused, (), bool), np.zeros((b, pad), bool)], 1),
      'retried': np.concatenate([stack(retried, (), bool), np.zeros((b, pad), bool)], 1),
      'reach_error': np.concatenate([stack(reach, (), np.float32), np.full((b, pad), np.nan, np.float32)],
                                    1).astype(np.float32),
      'success': np.asarray(states.info['success']),
      'failure': np.asarray(states.info['failure']).astype(np.int32),
      'steps': np.asarray(states.info['steps']).astype(np.int32),
      'prompt_tokens': np.asarray(states.spec.prompt_tokens),
      'prompt_img_ref': np.asarray(states.spec.prompt_img_ref),
      'prompt_mask': np.asarray(states.spec.prompt_mask),
      'active': active,
      'shape': np.asarray(states.spec.shape), 'texture': np.asarray(states.spec.texture),
      'obj_pos': np.concatenate([np.stack(positions, 1)] + [positions[-1][:, None]] * pad, 1),
      'milestones': np.concatenate([np.stack(milestones, 1)] + [milestones[-1][:, None]] * pad, 1),
      'milestones_total': total.astype(np.int32),
  }
  if subs:   # the sub-prompt methods: what E was told at each step (PAD / -1 / False after the end)
    for k, (name, fill) in enumerate((('subprompt_tokens', 0), ('subprompt_img_ref', -1), ('subprompt_mask', 0))):
      x = np.stack([s[k] for s in subs], 1)
      x = np.where(out['valid'][:, :n, None], x, fill).astype(x.dtype)
      out[name] = np.concatenate([x, np.full((b, pad) + x.shape[2:], fill, x.dtype)], 1)
  if 'dragged' in states.spec.goal:   # the rearrange family: how many objects the prompt asks to move
    out['num_dragged'] = np.asarray(states.spec.goal['dragged']).sum(-1).astype(np.int32)
  if record_images:
    last = obs[-1]
    sub_pad = np.zeros((b, pad) + img_shape, np.uint8)
    out['observations'] = np.concatenate([np.stack(obs, 1)] + [last[:, None]] * pad, 1)
    out['subgoals'] = np.concatenate([stack(subgoals, img_shape, np.uint8), sub_pad], 1)
    out['bank_images'] = np.asarray(states.bank_images)
    out['bank_mask'] = np.asarray(states.bank_mask)
  # Invalid steps repeat the last observation; subgoals there are zero (none was asked for).
  if record_images and n:
    out['subgoals'][:, :n] *= out['valid'][:, :n, None, None, None, None]
  return out


def run_episodes(loop: planner_lib.ClosedLoop, params, task: str, level: str, seed: int, episodes: int,
                 batch: int = 16, record_images: bool = True, progress: bool = True, desc: str = ''):
  """(arrays, timing): `episodes` eval-split episodes of (task, level, seed), in batches of `batch`."""
  if episodes < 1 or batch < 1:
    raise ValueError(f'episodes and batch must be >= 1, got {episodes}, {batch}')
  timing = {'plan_seconds': [], 'batch_seconds': []}
  parts = []
  bar = None
  if progress:
    from tqdm import tqdm
    bar = tqdm(total=episodes, desc=desc or f'{loop.method} {task} {level} s{seed}', unit='ep',
               leave=False)
  first = True
  for start in range(0, episodes, batch):
    count = min(batch, episodes - start)
    keys = eval_keys(task, level, seed, start, count)
    if count < batch:
      keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], batch - count, 0)], 0)
    t0 = time.perf_counter()
    # The first batch compiles; its plan times are kept apart so latency excludes compilation.
    tm = {} if first else timing
    arrays = run_batch(loop, params, keys, record_images, tm)
    if not first:
      timing['batch_seconds'].append(time.perf_counter() - t0)
    else:
      timing['first_batch_seconds'] = time.perf_counter() - t0
      timing['first_plan_seconds'] = tm.get('plan_seconds', [])
      timing['first_iter_seconds'] = tm.get('iter_seconds', [])
    first = False
    parts.append({k: v[:count] for k, v in arrays.items()})
    if bar is not None:
      bar.update(count)
  if bar is not None:
    bar.close()
  out = {k: np.concatenate([p[k] for p in parts], 0) for k in parts[0]}
  out['episode_index'] = np.arange(episodes, dtype=np.int32)
  timing['batch'] = batch
  return out, timing


def timing_summary(timing: dict) -> dict:
  """Planner latency per plan step and episodes/s, compile excluded where a second batch exists."""
  plan = timing['plan_seconds'] or timing.get('first_plan_seconds', [])
  # Without a warm batch, drop the first (compiling) plan call when more exist.
  if not timing['plan_seconds'] and len(plan) > 1:
    plan = plan[1:]
  batches = timing['batch_seconds']
  b = timing['batch']
  first_iters = timing.get('first_iter_seconds', [])
  if batches:
    eps, src = float(b * len(batches) / np.sum(batches)), 'warm batches'
  elif len(first_iters) > 1:
    # One batch only: its later steps ran warm; the first (compiling) step is taken as costing the same.
    eps, src = float(b / (np.mean(first_iters[1:]) * len(first_iters))), 'first batch, steps after the first'
  else:
    eps, src = float('nan'), 'n/a'
  prep = timing.get('prepare_seconds', [])
  return {
      'batch': b,
      'prepare_seconds_mean': float(np.mean(prep)) if prep else float('nan'),
      'plan_step_seconds_mean': float(np.mean(plan)) if plan else float('nan'),
      'plan_step_seconds_per_episode': float(np.mean(plan)) / b if plan else float('nan'),
      'warm_batches': len(batches),
      'episodes_per_second': eps,
      'episodes_per_second_source': src,
      'first_batch_seconds': float(timing.get('first_batch_seconds', float('nan'))),
  }


def probe_reach_error(arrays: dict, decode_fn, tol: float = 0.05) -> np.ndarray:
  """reach_error [N, T] for generated subgoals, from the object-position probe (metrics/probe.py):
  xy distance between where each object ended after the step and where the probe reads it in the
  subgoal, averaged over the objects the subgoal moves (decoded more than `tol` from where they stood;
  all active objects when none). NaN at invalid steps."""
  valid = arrays['valid']
  n, t = valid.shape
  kp = arrays['active'].shape[1]
  idx = np.argwhere(valid)
  out = np.full((n, t), np.nan, np.float32)
  if not len(idx):
    return out
  e, s = idx[:, 0], idx[:, 1]
  before = arrays['obj_pos'][e, s, :, :2]
  after = arrays['obj_pos'][e, s + 1, :, :2]
  active = arrays['active'][e]
  # Look-alike objects (a sweep's particles) are matched to where objects of their look ended.
  dec = decode_fn(arrays['subgoals'][e, s], arrays['shape'][e], arrays['texture'][e],
                  ref_pos=after, valid=active)[:, :kp, :2]
  moved = active & (np.linalg.norm(dec - before, axis=-1) > tol)
  sel = np.where(moved.any(-1, keepdims=True), moved, active)
  d = np.linalg.norm(after - dec, axis=-1)
  out[e, s] = (np.where(sel, d, 0.0).sum(-1) / np.maximum(sel.sum(-1), 1)).astype(np.float32)
  return out
