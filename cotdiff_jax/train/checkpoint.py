"""The one checkpoint layout of every stage.

<dir>/<step>/state  the TrainState (orbax StandardSave: params, ema_params, opt_state, rng, step)
<dir>/<step>/meta   JSON: stage, model_config, env_config (+ env_config_hash), command, step, git
                    commit, time and whatever the stage adds.
Orbax writes each step to a temporary directory and renames it when complete, so a crash mid-save
never replaces the last good checkpoint. `load_params` reads only the parameter subtree, as numpy,
so a checkpoint trained on GPU loads on a CPU-only machine for evaluation.
"""
from __future__ import annotations

import json
import os
import sys
import time
from typing import Any, Iterable

import jax
import numpy as np
import orbax.checkpoint as ocp

from envs.tabletop.version import software_versions

STATE, META = 'state', 'meta'


# ----------------------------------------------------------------------------------------- metadata

def _jsonable(x):
  if hasattr(x, 'to_dict'):                   # ml_collections.ConfigDict / FrozenConfigDict
    return _jsonable(x.to_dict())
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, (np.generic, np.ndarray)) or hasattr(x, '__jax_array__'):
    return np.asarray(x).tolist()
  if x is None or isinstance(x, (bool, int, float, str)):
    return x
  return repr(x)


def git_commit() -> str | None:
  """HEAD's full commit, '-dirty' when the tree has uncommitted changes (envs.tabletop.version)."""
  from envs.tabletop import version
  return version.git_commit()


def env_hash_of_dict(env_config: dict) -> str:
  """Same hash as envs.tabletop.config.env_config_hash, computed from the plain dict."""
  import hashlib
  blob = json.dumps(env_config, sort_keys=True).encode()
  return hashlib.sha256(blob).hexdigest()[:16]


def make_meta(stage: str, model_config: Any, env_config: Any = None, command: str | None = None,
              **extra) -> dict:
  """Metadata for save(). Configs may be ConfigDicts or dicts; command defaults to this process's."""
  env = _jsonable(env_config) if env_config is not None else None
  meta = dict(stage=stage, model_config=_jsonable(model_config), env_config=env,
              env_config_hash=env_hash_of_dict(env) if env is not None else None,
              command=command if command is not None else ' '.join([sys.executable] + sys.argv),
              git_commit=git_commit(), software=software_versions())
  meta.update(_jsonable(extra))
  return meta


def _lookup(meta: dict, field: str):
  node = meta
  for part in field.split('.'):
    if not isinstance(node, dict) or part not in node:
      return '<missing>'
    node = node[part]
  return node


def _diff(a, b, prefix: str) -> list[str]:
  if isinstance(a, dict) and isinstance(b, dict):
    out = []
    for k in sorted(set(a) | set(b)):
      out += _diff(a.get(k, '<missing>'), b.get(k, '<missing>'), f'{prefix}.{k}')
    return out
  return [] if a == b else [f'{prefix}: {a!r} != {b!r}']


def check_compatible(meta_a: dict, meta_b: dict, fields: Iterable[str]) -> None:
  """Raises ValueError listing every differing (nested, dotted) field among `fields`.

  e.g. check_compatible(stage1_meta, wanted, ['env_config_hash', 'model_config.align']).
  """
  diffs = []
  for f in fields:
    diffs += _diff(_lookup(meta_a, f), _lookup(meta_b, f), f)
  if diffs:
    raise ValueError(f'incompatible checkpoint ({meta_a.get("stage", "?")} vs '
                     f'{meta_b.get("stage", "?")}): ' + '; '.join(diffs))


# ---------------------------------------------------------------------------------------- manager

def open_manager(directory: str, keep: int = 3, every: int = 1000, async_save: bool = False
                 ) -> ocp.CheckpointManager:
  """keep: checkpoints kept (oldest deleted); every: save() is a no-op except every `every` steps,
  unless forced (the end of a stage). async_save overlaps writing with training; call
  mgr.wait_until_finished() (or close()) before the process exits."""
  if keep < 1 or every < 1:
    raise ValueError(f'keep and every must be >= 1, got keep={keep}, every={every}')
  # Exact multiples of `every` only (orbax's default policy would also save the first step it sees).
  options = ocp.CheckpointManagerOptions(
      max_to_keep=keep, create=True, enable_async_checkpointing=async_save,
      should_save_fn=lambda step, last_saved: step % every == 0)
  return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_handlers={
      STATE: ocp.StandardCheckpointHandler(), META: ocp.JsonCheckpointHandler()})


def save(mgr: ocp.CheckpointManager, step: int, state, meta: dict, force: bool = False) -> bool:
  """Saves at multiples of `every` (or when forced). Returns whether a checkpoint was written."""
  step = int(step)
  meta = dict(_jsonable(meta), step=step, saved_at=time.strftime('%Y-%m-%dT%H:%M:%S'))
  return mgr.save(step, force=force, args=ocp.args.Composite(**{
      STATE: ocp.args.StandardSave(state), META: ocp.args.JsonSave(meta)}))


def restore_latest(mgr: ocp.CheckpointManager, template):
  """(state, meta) of the latest checkpoint, laid out (dtypes, shardings) like `template`, or None
  when the directory has none. template: a TrainState built exactly as for a fresh run."""
  mgr.wait_until_finished()
  step = mgr.latest_step()
  if step is None:
    return None
  out = mgr.restore(step, args=ocp.args.Composite(**{
      STATE: ocp.args.StandardRestore(template), META: ocp.args.JsonRestore()}))
  return out[STATE], out[META]


def read_meta(directory: str, step: int | None = None) -> dict:
  mgr = _reader(directory)
  step = _pick_step(mgr, directory, step)
  return mgr.restore(step, args=ocp.args.Composite(**{META: ocp.args.JsonRestore()}))[META]


def latest_step(directory: str) -> int | None:
  """The newest step saved in a stage's checkpoint dir (None when it holds none)."""
  if not os.path.isdir(directory) or not os.listdir(directory):
    return None
  return _reader(directory).latest_step()


def load_params(directory: str, which: str = 'ema', step: int | None = None):
  """(params, meta) for evaluation: the EMA ('ema') or raw ('params') weights as numpy arrays,
  from the latest checkpoint (or `step`). Optimizer moments are not read."""
  key = {'ema': 'ema_params', 'params': 'params'}.get(which)
  if key is None:
    raise ValueError(f"which must be 'ema' or 'params', got {which!r}")
  mgr = _reader(directory)
  step = _pick_step(mgr, directory, step)
  tree = mgr.item_metadata(step)[STATE].tree
  sub = {key: tree[key]}
  item = jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), sub)
  restore_args = jax.tree.map(lambda m: ocp.RestoreArgs(restore_type=np.ndarray), sub)
  out = mgr.restore(step, args=ocp.args.Composite(**{
      STATE: ocp.args.PyTreeRestore(item=item, restore_args=restore_args, partial_restore=True),
      META: ocp.args.JsonRestore()}))
  return out[STATE][key], out[META]


def _reader(directory: str) -> ocp.CheckpointManager:
  directory = os.path.abspath(directory)
  if not os.path.isdir(directory):
    raise FileNotFoundError(f'no checkpoint directory {directory}')
  options = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False)
  return ocp.CheckpointManager(directory, options=options, item_handlers={
      STATE: ocp.PyTreeCheckpointHandler(), META: ocp.JsonCheckpointHandler()})


def _pick_step(mgr, directory: str, step: int | None) -> int:
  steps = mgr.all_steps()
  if not steps:
    raise FileNotFoundError(f'no checkpoint in {directory}')
  if step is None:
    return max(steps)
  if step not in steps:
    raise FileNotFoundError(f'no checkpoint at step {step} in {directory}; have {sorted(steps)}')
  return step
