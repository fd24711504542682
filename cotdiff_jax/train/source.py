"""Data sources: keyframe chains for `cotdiff_jax.data.sample_transitions`, train split only.

Every source is a pure function of (config, step): `batch(step)` draws the global transition batch of
that step from the chains of refresh r = step // refresh_every, with a key folded from (seed, step).
So a resumed run sees exactly the batches an uninterrupted one would have seen.

  OnDeviceSource    regenerates oracle episodes on device from seeds: refresh r of task T uses
                    episode indices [r*E, (r+1)*E) of (T, level, 'train', seed) (envs.rollout).
                    With a cache dir (the config's chain_cache) each (task, refresh) is kept there once made,
                    so that a run resumed on the same machine, or one made ready by
                    experiments.cache_chains, reads it instead of rolling it out again.
  DatasetSource     chains read once from experiments.generate_data dirs (refused unless train split
                    and the run's env config).
  SyntheticSource   moving coloured squares in the chain format: tests, and machines where the
                    physics cannot run. Not the benchmark.
"""
from __future__ import annotations

import functools
import glob
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax import data as datalib
from envs.tabletop import assets

CACHE_FORMAT = 1


@functools.lru_cache(maxsize=None)
def envs_source_digest() -> str:
  """sha256 of the envs package's Python sources: a cached rollout made by other physics, oracle or
  rendering code is never read back (the benchmark version alone is not bumped for every fix). Read
  once per process: the code a process runs is the code it imported."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(assets.__file__)))
  h = hashlib.sha256()
  for path in sorted(glob.glob(os.path.join(root, '**', '*.py'), recursive=True)):
    h.update(os.path.relpath(path, root).encode())
    with open(path, 'rb') as f:
      h.update(f.read())
  return h.hexdigest()


def chain_cache_key(env_config: dict, task: str, level: str, seed: int, start: int, count: int,
                    shuffled_ties: bool) -> str:
  """What one cached rollout depends on: the env config, the episodes' ids, the oracle's tie rule,
  the envs code and the backend (rollouts on GPU and CPU differ in float rounding)."""
  blob = json.dumps(dict(format=CACHE_FORMAT, env=env_config, task=task, level=level, split='train', seed=seed,
                         start=start, count=count, shuffled_ties=bool(shuffled_ties),
                         envs=envs_source_digest(), backend=jax.default_backend()),
                    sort_keys=True, default=str)
  return hashlib.sha256(blob.encode()).hexdigest()[:20]


def load_or_make_chains(path: str, make) -> tuple[dict, bool]:
  """(chains, loaded): the chains saved at path, else make() saved there. Written to a temporary file
  and renamed, so an interrupted write never leaves a file that a later run would read."""
  if os.path.exists(path):
    with np.load(path) as z:
      return {k: jnp.asarray(z[k]) for k in z.files}, True
  chains = make()
  os.makedirs(os.path.dirname(path) or '.', exist_ok=True)
  tmp = f'{path}.tmp{os.getpid()}'
  with open(tmp, 'wb') as f:
    np.savez(f, **jax.device_get(chains))
  os.replace(tmp, path)
  return chains, False


class _Source:
  """Caches the chains of the current refresh; batch(step) -> transition batch (device arrays)."""
  refresh_every: int = 0

  def __init__(self, batch_size: int, seed: int):
    self.batch_size, self.seed = batch_size, seed
    self._refresh, self._chains = None, None
    self._sample = jax.jit(datalib.sample_transitions, static_argnums=2)

  def chains(self, refresh: int) -> dict:
    raise NotImplementedError

  def refresh_of(self, step: int) -> int:
    return step // self.refresh_every if self.refresh_every > 0 else 0

  def current_chains(self, step: int) -> dict:
    r = self.refresh_of(step)
    if r != self._refresh:
      self._chains, self._refresh = None, None        # free the old chains before making new ones
      self._chains, self._refresh = self.chains(r), r
    return self._chains

  def batch(self, step: int) -> dict:
    chains = self.current_chains(step)
    key = jax.random.fold_in(jax.random.key(self.seed), step)
    return self._sample(chains, key, self.batch_size)


class OnDeviceSource(_Source):
  def __init__(self, env_config, tasks, level: str, episodes: int, refresh_every: int, seed: int,
               batch_size: int, shuffled_ties: bool = False, cache_dir: str = ''):
    super().__init__(batch_size, seed)
    from envs import rollout
    from envs.tabletop import config as envcfg
    from envs.tabletop import env as envlib
    self.tasks, self.level, self.episodes, self.refresh_every = tuple(tasks), level, episodes, refresh_every
    self.shuffled_ties, self.cache_dir = bool(shuffled_ties), cache_dir
    self._rollout = rollout
    self._fns, self._exe, self._env_dicts = {}, {}, {}
    self.loaded: dict[int, list[str]] = {}   # per refresh: the tasks read from the cache
    self.pushes = []   # per task: its primitive is a push (the batches' `push`)
    self.order_free = []   # per task: its order is free (the batches' `sub_allowed`)
    self.oracle_stats: dict[int, dict] = {}
    for t in self.tasks:
      cfg = env_config.copy_and_resolve_references()
      cfg.task, cfg.level = t, level
      env = envlib.make_env(t, level, cfg)
      self._env_dicts[t] = envcfg.env_config_dict(cfg)
      self._fns[t] = rollout.make_rollout_fn(env, shuffled_ties=shuffled_ties)
      self.pushes.append(env.task.primitive == 'push')
      self.order_free.append(env.task.order_free)

  def _executables(self, keys: dict) -> dict:
    """One compiled rollout per task of keys, compiled in parallel threads on first use (every refresh
    has the same shapes, so later refreshes reuse them)."""
    todo = [t for t in keys if t not in self._exe]
    if todo:
      self._exe.update(self._rollout.compile_in_parallel({t: self._fns[t] for t in todo},
                                                         {t: keys[t] for t in todo}))
    return self._exe

  def cache_path(self, task: str, refresh: int) -> str:
    key = chain_cache_key(self._env_dicts[task], task, self.level, self.seed, refresh * self.episodes,
                          self.episodes, self.shuffled_ties)
    return os.path.join(self.cache_dir, f'{task}_r{refresh}_{key}.npz')

  def task_chains(self, refresh: int) -> dict:
    """{task: its rollout chains of this refresh}, from the cache where they are there."""
    keys = {t: self._rollout.episode_keys(t, self.level, 'train', self.seed, refresh * self.episodes,
                                          self.episodes) for t in self.tasks}
    paths = {t: self.cache_path(t, refresh) for t in self.tasks} if self.cache_dir else {}
    exe = self._executables({t: keys[t] for t in self.tasks if not os.path.exists(paths.get(t, ''))})
    roll = lambda t: exe[t](self._fns[t].place(keys[t]))
    if not self.cache_dir:
      return {t: roll(t) for t in self.tasks}
    out, loaded = {}, []
    for t in self.tasks:
      out[t], hit = load_or_make_chains(paths[t], lambda t=t: roll(t))
      if hit:
        loaded.append(t)
    self.loaded[refresh] = loaded
    return out

  def chains(self, refresh: int) -> dict:
    per_task = self.task_chains(refresh)
    parts = [per_task[t] for t in self.tasks]
    # Oracle outcomes of every episode generated, per refresh (a resumed run overwrites, not adds).
    self.oracle_stats[refresh] = {t: self._rollout.oracle_stats(p) for t, p in zip(self.tasks, parts)}
    out = datalib.concat_chains(parts, self.pushes, self.order_free)
    if not bool(jnp.any(out['success'])):
      raise RuntimeError(f'refresh {refresh}: no successful oracle episode among {len(parts)} x '
                         f'{self.episodes}; raise data.episodes_per_refresh')
    return out


class DatasetSource(_Source):
  def __init__(self, dirs, env_config, batch_size: int, seed: int):
    super().__init__(batch_size, seed)
    from envs import dataset
    from envs.tabletop.tasks import registry
    parts, push, order_free = [], [], []
    for d in dirs:
      meta = dataset.open_meta(d)
      if meta['split'] != 'train':
        raise ValueError(f'{d}: split {meta["split"]!r}; training reads only the train split')
      want = env_config.copy_and_resolve_references()
      want.task, want.level = meta['task'], meta['level']
      _, arrays = dataset.load(d, expect_env_config=want)
      parts.append(arrays)
      task = registry.get_task(meta['task'], meta['level'])
      push.append(task.primitive == 'push')
      order_free.append(task.order_free)
    self._all = datalib.to_device(datalib.concat_chains(parts, push, order_free))

  def chains(self, refresh: int) -> dict:
    return self._all


class SyntheticSource(_Source):
  """E episodes of N steps: step i moves square (i mod Kp) to a new place; the action is that move."""

  def __init__(self, env_config, episodes: int, refresh_every: int, seed: int, batch_size: int,
               steps: int = 2, objects: int = 2):
    super().__init__(batch_size, seed)
    self.refresh_every = refresh_every
    self._make = jax.jit(functools.partial(
        synthetic_chains, views=len(env_config.views), height=env_config.height,
        width=env_config.width, prompt_len=env_config.prompt_len, sub_len=env_config.subprompt_len,
        steps=steps, objects=objects, episodes=episodes))

  def chains(self, refresh: int) -> dict:
    return self._make(jax.random.fold_in(jax.random.key(self.seed + 7919), refresh))


def _square_image(pos, colors, height, width, views):
  """u8 [V, H, W, 3] and ids u8 [V, H, W]: squares of half-size 0.05 m at world (x, y), top-view
  pixel convention of docs/architecture.md; the second view is the first flipped (a stand-in)."""
  r = 0.25 + (jnp.arange(height) + 0.5) * 0.5 / height
  cc = -0.5 + (jnp.arange(width) + 0.5) * 1.0 / width
  inside = ((jnp.abs(r[None, :, None] - pos[:, 0, None, None]) < 0.05)
            & (jnp.abs(cc[None, None, :] - pos[:, 1, None, None]) < 0.05))          # [K, H, W]
  ids = jnp.max(inside * (jnp.arange(pos.shape[0]) + 1)[:, None, None], 0).astype(jnp.uint8)
  lut = jnp.concatenate([jnp.full((1, 3), 200, jnp.uint8), colors], 0)
  rgb = lut[ids]
  stack = [rgb, rgb[::-1]][:views]
  return jnp.stack(stack), jnp.stack([ids, ids[::-1]][:views])


def synthetic_chains(key, *, views, height, width, prompt_len, sub_len, steps, objects, episodes):
  def one(k):
    kc, kp, km, kt = jax.random.split(k, 4)
    colors = jax.random.randint(kc, (objects, 3), 0, 180).astype(jnp.uint8)
    lo = jnp.array([assets.WORKSPACE_X[0] + 0.06, assets.WORKSPACE_Y[0] + 0.06])
    hi = jnp.array([assets.WORKSPACE_X[1] - 0.06, assets.WORKSPACE_Y[1] - 0.06])
    start = jax.random.uniform(kp, (objects, 2), minval=lo, maxval=hi)
    targets = jax.random.uniform(km, (steps, 2), minval=lo, maxval=hi)

    def body(pos, i):
      who = i % objects
      new = pos.at[who].set(targets[i])
      action = jnp.concatenate([pos[who], jnp.zeros(1), targets[i], jnp.zeros(1)])
      moved = jnp.arange(objects) == who
      return new, (new, action, moved)

    _, (poses, actions, moved) = jax.lax.scan(body, start, jnp.arange(steps))
    all_pos = jnp.concatenate([start[None], poses], 0)
    frames, ids = jax.vmap(lambda p: _square_image(p, colors, height, width, views))(all_pos)
    lut = jnp.concatenate([jnp.zeros((steps, 1), bool), moved], 1)                  # [N, 1+K]
    ids32 = ids.astype(jnp.int32)                                                   # [N+1, V, H, W]
    hit = jax.vmap(lambda l, a, b: l[a] | l[b])(lut, ids32[:-1], ids32[1:])
    cm = hit
    tokens = jax.random.randint(kt, (prompt_len,), 3, 20)
    bank = jnp.concatenate([frames[-1:], jnp.zeros((objects,) + frames.shape[1:], jnp.uint8)], 0)
    return {
        'frames': frames, 'change_mask': cm, 'action_valid': jnp.ones((steps,), bool),
        'actions': actions.astype(jnp.float32), 'moved': moved,
        'prompt_tokens': tokens.astype(jnp.int32), 'prompt_img_ref': jnp.zeros((prompt_len,), jnp.int32),
        'prompt_mask': jnp.arange(prompt_len) < 8,
        'bank_images': bank, 'bank_mask': jnp.arange(objects + 1) < 1,
        'sub_tokens': jnp.zeros((steps, sub_len), jnp.int32),
        'sub_img_ref': jnp.zeros((steps, sub_len), jnp.int32), 'sub_mask': jnp.zeros((steps, sub_len), bool),
        'shape': jnp.zeros((objects,), jnp.int32), 'success': jnp.array(True),
    }

  return jax.vmap(one)(jax.random.split(key, episodes))


def source_kind(c) -> str:
  """c.data.source with 'auto' resolved: 'dataset' when dataset dirs are given, else 'ondevice'."""
  if c.data.source == 'auto':
    return 'dataset' if c.data.dirs else 'ondevice'
  return c.data.source


def trained_tasks(c) -> list[str]:
  """The tasks a run trains on: its datasets' tasks (in dir order, once each) when it reads datasets,
  else data.tasks."""
  if source_kind(c) != 'dataset':
    return list(c.data.tasks)
  from envs import dataset
  tasks = [dataset.open_meta(d)['task'] for d in c.data.dirs]
  return list(dict.fromkeys(tasks))


def make_source(c, batch_size: int) -> _Source:
  """The configured source (c: experiments/configs/train.py config). 'auto' = dataset dirs if given,
  else on-device rollouts."""
  d = c.data
  kind = source_kind(c)
  if kind == 'dataset':
    return DatasetSource(tuple(d.dirs), c.env, batch_size, d.seed)
  if kind == 'synthetic':
    return SyntheticSource(c.env, d.episodes_per_refresh, d.refresh_every, d.seed, batch_size)
  return OnDeviceSource(c.env, d.tasks, d.level, d.episodes_per_refresh, d.refresh_every, d.seed,
                        batch_size, bool(d.get('shuffled_ties', False)), str(c.get('chain_cache', '')))
