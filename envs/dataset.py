"""Versioned on-disk keyframe datasets: a resumable writer and a validating reader. No pickle.

Layout of a dataset directory (docs/data_format.md):
  meta.json           format name and version, benchmark version, the env config in full and its hash,
                      task, level, split, seed, episodes, shard size, and every field's dtype and
                      per-episode shape
  shard_00000.npz ... numpy .npz (np.savez_compressed, allow_pickle never needed), one array per field
                      with a leading episode axis; written to a temporary name and renamed, so a
                      shard either exists whole or not at all
  summary.json        written at the end: task, episodes, oracle_success_rate and counts
"""
from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from envs.tabletop import config as envcfg, version

FORMAT = 'cotdiff_jax.keyframes'
FORMAT_VERSION = 1
META = 'meta.json'
SUMMARY = 'summary.json'


class DatasetError(ValueError):
  pass


def shard_name(i: int) -> str:
  return f'shard_{i:05d}.npz'


def field_spec(arrays: dict) -> dict:
  """{name: {'dtype': str, 'shape': per-episode shape}} of one batch of arrays."""
  return {k: {'dtype': str(np.asarray(v).dtype), 'shape': list(np.asarray(v).shape[1:])}
          for k, v in sorted(arrays.items())}


def _atomic_write_bytes(path: str, write):
  d = os.path.dirname(path) or '.'
  fd, tmp = tempfile.mkstemp(dir=d, prefix='.tmp_', suffix=os.path.basename(path))
  try:
    with os.fdopen(fd, 'wb') as f:
      write(f)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def write_json(path: str, obj) -> None:
  _atomic_write_bytes(path, lambda f: f.write(json.dumps(obj, indent=1, sort_keys=True).encode()))


def read_json(path: str):
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise DatasetError(f'{path}: cannot read ({e})') from None


def make_meta(cfg, split: str, seed: int, episodes: int, shard_size: int) -> dict:
  return {
      'format': FORMAT, 'format_version': FORMAT_VERSION, 'benchmark_version': cfg.version,
      'task': cfg.task, 'level': cfg.level, 'split': split, 'seed': seed, 'episodes': episodes,
      'shard_size': shard_size, 'env_config': envcfg.env_config_dict(cfg),
      'env_hash': envcfg.env_config_hash(cfg), 'software': version.software_versions(), 'fields': None,
  }


class Writer:
  """Writes shards in order; reopening the same directory with the same request resumes."""

  def __init__(self, out_dir: str, meta: dict):
    self.dir = out_dir
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, META)
    if os.path.exists(path):
      old = read_json(path)
      diffs = [f'{k}: {old.get(k)!r} (on disk) != {meta[k]!r} (requested)'
               for k in meta if k != 'fields' and old.get(k) != meta[k]]
      if diffs:
        raise DatasetError(f'{path}: the directory holds a different dataset; refusing to mix. '
                           'Differences: ' + '; '.join(diffs))
      meta = old
    else:
      write_json(path, meta)
    self.meta = meta

  @property
  def num_shards(self) -> int:
    return -(-self.meta['episodes'] // self.meta['shard_size'])

  def done_shards(self) -> list[int]:
    return [i for i in range(self.num_shards) if os.path.exists(os.path.join(self.dir, shard_name(i)))]

  def write_shard(self, i: int, arrays: dict) -> None:
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    spec = field_spec(arrays)
    if self.meta['fields'] is None:
      self.meta['fields'] = spec
      write_json(os.path.join(self.dir, META), self.meta)
    elif spec != self.meta['fields']:
      raise DatasetError(f'{self.dir}: shard {i} does not match the fields in {META}')
    _atomic_write_bytes(os.path.join(self.dir, shard_name(i)), lambda f: np.savez_compressed(f, **arrays))

  def write_summary(self, summary: dict) -> None:
    write_json(os.path.join(self.dir, SUMMARY), summary)


def open_meta(data_dir: str, expect_env_config=None) -> dict:
  """Read and validate meta.json; with expect_env_config, refuse a dataset made with another config."""
  path = os.path.join(data_dir, META)
  if not os.path.exists(path):
    raise DatasetError(f'{data_dir}: no {META}; not a dataset written by experiments.generate_data')
  meta = read_json(path)
  if meta.get('format') != FORMAT:
    raise DatasetError(f'{path}: field "format" is {meta.get("format")!r}, expected {FORMAT!r}')
  if meta.get('format_version') != FORMAT_VERSION:
    raise DatasetError(f'{path}: field "format_version" is {meta.get("format_version")!r}, '
                       f'this reader reads version {FORMAT_VERSION}')
  if not isinstance(meta.get('fields'), dict):
    raise DatasetError(f'{path}: field "fields" missing (no shard was ever written)')
  if expect_env_config is not None:
    want = envcfg.env_config_dict(expect_env_config)
    diffs = envcfg.diff_env_configs(meta['env_config'], want)
    if diffs:
      raise DatasetError(f'{path}: dataset env config differs from the one requested: ' + '; '.join(diffs))
  return meta


def read_shard(data_dir: str, i: int, meta: dict) -> dict:
  path = os.path.join(data_dir, shard_name(i))
  try:
    with np.load(path, allow_pickle=False) as z:
      arrays = {k: z[k] for k in z.files}
  except (OSError, ValueError) as e:
    raise DatasetError(f'{path}: cannot read ({e})') from None
  fields = meta['fields']
  missing = sorted(set(fields) - set(arrays))
  if missing:
    raise DatasetError(f'{path}: missing field(s) {missing}')
  n = None
  for k, want in fields.items():
    a = arrays[k]
    if str(a.dtype) != want['dtype']:
      raise DatasetError(f'{path}: field {k!r} has dtype {a.dtype}, expected {want["dtype"]}')
    if list(a.shape[1:]) != want['shape']:
      raise DatasetError(f'{path}: field {k!r} has per-episode shape {list(a.shape[1:])}, '
                         f'expected {want["shape"]}')
    if n is None:
      n = a.shape[0]
    elif a.shape[0] != n:
      raise DatasetError(f'{path}: field {k!r} has {a.shape[0]} episodes, other fields {n}')
  return {k: arrays[k] for k in fields}


def load(data_dir: str, expect_env_config=None, max_episodes: int | None = None):
  """(meta, arrays): every shard concatenated, validated."""
  meta = open_meta(data_dir, expect_env_config)
  num = -(-meta['episodes'] // meta['shard_size'])
  parts = []
  total = 0
  for i in range(num):
    if not os.path.exists(os.path.join(data_dir, shard_name(i))):
      raise DatasetError(f'{data_dir}: {shard_name(i)} missing (an interrupted run? rerun '
                         'experiments.generate_data with the same arguments to resume)')
    parts.append(read_shard(data_dir, i, meta))
    total += len(next(iter(parts[-1].values())))
    if max_episodes is not None and total >= max_episodes:
      break
  arrays = {k: np.concatenate([p[k] for p in parts], 0) for k in meta['fields']}
  if max_episodes is not None:
    arrays = {k: v[:max_episodes] for k, v in arrays.items()}
  return meta, arrays
