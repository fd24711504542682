"""Training data: keyframe chains (from disk or generated on device) -> transition batches.

A chain is the dict `envs.rollout` returns (docs/data_format.md), with a leading episode axis E.
A transition batch is what every training stage consumes:

  x0          u8  [B, V, H, W, 3]   first keyframe of the episode
  xi          u8  [B, V, H, W, 3]   keyframe i (the current observation)
  xnext       u8  [B, V, H, W, 3]   keyframe i + 1 (the subgoal to generate / reach)
  change_mask bool [B, V, H, W]     pixels of objects that moved from i to i + 1
  step        i32 [B]               i
  prompt_tokens / prompt_img_ref / prompt_mask   [B, L]
  bank_images u8 [B, S, V, H, W, 3], bank_mask bool [B, S]   (S = the largest bank over the tasks mixed)
  sub_tokens / sub_img_ref / sub_mask [B, Ls]    privileged sub-prompt of step i
  action      f32 [B, 6]            oracle primitive i
  sub_allowed bool [B, S]           bank slots the sub-prompt's object to move may be: its own, and in
                                    an order-free task the objects of later steps worded the same
                                    (selector.allowed_first_objects; the step selector's set target)
  sub_done    bool [B, S]           bank slots whose object the episode moved before step i
                                    (moved_before; the step selector's done head)
  sub_memory  bool [B, S, 2]        bank slots the episode's sub-prompts before step i named, as the
                                    object to move (channel 0) or as another image (1)
                                    (selector.memory_before; the step selector's memory)
  push        bool [B]              the episode's task pushes (its action is a spatula push)
  yaw_symmetry i32 [B]              symmetry order of the object moved in step i (0 = continuous)
  ximag       u8  [B, V, H, W, 3]   the planner's teacher-forced subgoal of step i; only where every
                                    chain holds IMAGINED_FIELD (experiments.imagine_subgoals)

Only successful oracle episodes are used, and only valid steps. Everything is jittable so that on the
GPU the whole pipeline (rollout -> transitions) stays on device.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax.nn import selector
from envs.tabletop import assets

CHAIN_FIELDS = ('frames', 'change_mask', 'action_valid', 'actions', 'moved', 'prompt_tokens',
                'prompt_img_ref', 'prompt_mask', 'bank_images', 'bank_mask', 'sub_tokens', 'sub_img_ref',
                'sub_mask', 'shape', 'success')
# Optional chain field u8 [E, N, V, H, W, 3]: subgoal k = E(x_0, x_k, P), written by
# experiments.imagine_subgoals so that F can train on the subgoals it will be given (policy.imagined).
IMAGINED_FIELD = 'planner_subgoals'


def pad_bank(chains: dict, size: int) -> dict:
  """Pad the image bank to `size` entries so chains of different families can be mixed."""
  s = chains['bank_images'].shape[1]
  if s > size:
    raise ValueError(f'bank has {s} images, more than the requested {size}')
  if s == size:
    return chains
  xp = jnp if isinstance(chains['bank_images'], jax.Array) else np
  pad = lambda a: xp.concatenate([a, xp.zeros((a.shape[0], size - s) + a.shape[2:], a.dtype)], 1)
  return dict(chains, bank_images=pad(chains['bank_images']), bank_mask=pad(chains['bank_mask']))


def pad_steps(chains: dict, n: int) -> dict:
  """Pad the step axis to n primitives (n + 1 frames) so tasks with other chain lengths can be mixed."""
  cur = chains['actions'].shape[1]
  if cur == n:
    return chains
  if cur > n:
    raise ValueError(f'chain has {cur} steps, more than the requested {n}')
  xp = jnp if isinstance(chains['actions'], jax.Array) else np
  out = dict(chains)
  for k in ('frames', 'frame_ids', 'frame_valid', 'obj_pos', 'obj_yaw'):
    if k in chains:
      a = chains[k]
      out[k] = xp.concatenate([a, xp.repeat(a[:, -1:], n - cur, 1)], 1)
  for k in ('change_mask', 'action_valid', 'actions', 'moved', 'sub_tokens', 'sub_img_ref', 'sub_mask',
            'unsettled', 'clipped', IMAGINED_FIELD):
    if k in chains:
      a = chains[k]
      out[k] = xp.concatenate([a, xp.zeros((a.shape[0], n - cur) + a.shape[2:], a.dtype)], 1)
  return out


def concat_chains(parts: list[dict], push=None, order_free=None) -> dict:
  """Mix chains of several tasks: pad banks, step axes and the moved-object slots (families have
  different slot counts), then concatenate the episodes. push / order_free: one bool per part, whether
  its task's primitive is a push / its task's order is free (the task attributes; the chains' 'push' and
  'order_free' [E]); None = no part's."""
  flags = {name: _part_flags(f, len(parts), name) for name, f in (('push', push), ('order_free', order_free))}
  imagined = [IMAGINED_FIELD in p for p in parts]
  if any(imagined) and not all(imagined):
    raise ValueError(f'{sum(imagined)} of {len(parts)} chains hold {IMAGINED_FIELD}; mix all or none')
  fields = CHAIN_FIELDS + ((IMAGINED_FIELD,) if all(imagined) else ())
  size = max(p['bank_images'].shape[1] for p in parts)
  n = max(p['actions'].shape[1] for p in parts)
  parts = [pad_steps(pad_bank({k: p[k] for k in fields}, size), n) for p in parts]
  xp = jnp if isinstance(parts[0]['actions'], jax.Array) else np
  # shape/active have K per family; the batch only needs the moved object's symmetry, precompute it
  sym = [moved_symmetry(p) for p in parts]
  k_max = max(p['moved'].shape[-1] for p in parts)
  parts = [dict(p, moved=xp.concatenate(
      [p['moved'], xp.zeros(p['moved'].shape[:-1] + (k_max - p['moved'].shape[-1],), bool)], -1))
      for p in parts]
  out = {k: xp.concatenate([p[k] for p in parts], 0) for k in fields if k != 'shape'}
  out['step_symmetry'] = xp.concatenate(sym, 0)
  for name, f in flags.items():
    out[name] = xp.concatenate([xp.full((p['actions'].shape[0],), v) for p, v in zip(parts, f)], 0)
  return out


def _part_flags(flags, n: int, name: str) -> list[bool]:
  flags = [False] * n if flags is None else [bool(f) for f in flags]
  if len(flags) != n:
    raise ValueError(f'{name} has {len(flags)} flags for {n} parts')
  return flags


def moved_symmetry(chains: dict):
  """i32 [E, N]: symmetry order of the (first) object moved in each step (0 when none moved)."""
  xp = jnp if isinstance(chains['moved'], jax.Array) else np
  moved = chains['moved']
  slot = xp.argmax(moved, -1)
  shape = xp.take_along_axis(chains['shape'][:, : moved.shape[-1]], slot, 1)
  sym = xp.asarray(assets.SYMMETRY_ORDER)[shape]
  return xp.where(moved.any(-1), sym, 0).astype(np.int32)


def moved_before(moved, step, bank_size: int):
  """bool [B, bank_size]: the bank slots whose object moved in one of the steps before `step` (i32 [B]).
  moved: bool [B, N, Kp], the chains' per-step moved pickables; bank slot 1 + k holds pickable k's crop
  (slot 0, the goal scene, is never done)."""
  b, n, kp = moved.shape
  before = jnp.arange(n)[None, :, None] < step[:, None, None]
  done = jnp.any(moved & before, 1)[:, : bank_size - 1]
  return jnp.zeros((b, bank_size), bool).at[:, 1: 1 + done.shape[1]].set(done)


def sample_transitions(chains: dict, key, batch_size: int) -> dict:
  """A batch of (episode, step) pairs drawn uniformly over valid steps of successful episodes."""
  valid = chains['action_valid'] & chains['success'][:, None]
  e_n = valid.shape
  flat = valid.reshape(-1)
  logits = jnp.where(flat, 0.0, -jnp.inf)
  idx = jax.random.categorical(key, logits, shape=(batch_size,))
  e, i = idx // e_n[1], idx % e_n[1]
  frames = chains['frames']
  sym = chains['step_symmetry'] if 'step_symmetry' in chains else moved_symmetry(chains)
  extra = {'ximag': chains[IMAGINED_FIELD][e, i]} if IMAGINED_FIELD in chains else {}
  flag = lambda k: chains[k][e] if k in chains else jnp.zeros(e.shape, bool)
  allowed = selector.allowed_first_objects(
      chains['sub_tokens'][e], chains['sub_img_ref'][e], chains['sub_mask'][e], valid[e], i,
      flag('order_free'), chains['bank_mask'].shape[1])
  return {**extra,
      'x0': frames[e, 0], 'xi': frames[e, i], 'xnext': frames[e, i + 1],
      'change_mask': chains['change_mask'][e, i], 'step': i.astype(jnp.int32),
      'prompt_tokens': chains['prompt_tokens'][e], 'prompt_img_ref': chains['prompt_img_ref'][e],
      'prompt_mask': chains['prompt_mask'][e],
      'bank_images': chains['bank_images'][e], 'bank_mask': chains['bank_mask'][e],
      'sub_tokens': chains['sub_tokens'][e, i], 'sub_img_ref': chains['sub_img_ref'][e, i],
      'sub_mask': chains['sub_mask'][e, i], 'sub_allowed': allowed,
      'sub_done': moved_before(chains['moved'][e], i, chains['bank_mask'].shape[1]),
      'sub_memory': selector.memory_before(chains['sub_tokens'][e], chains['sub_img_ref'][e],
                                           chains['sub_mask'][e], valid[e], i, chains['bank_mask'].shape[1]),
      'action': chains['actions'][e, i], 'yaw_symmetry': sym[e, i], 'push': flag('push'),
  }


def to_device(chains: dict) -> dict:
  return {k: jnp.asarray(v) for k, v in chains.items()}
