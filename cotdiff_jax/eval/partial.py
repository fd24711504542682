"""The partial file of an interrupted evaluation (experiments.evaluate --resume; docs/evaluation.md).

  <json>.partial = {"key": run_key(...),
                    "pairs": {"<task>/s<seed>": {"outcome", "timing", "failures", "device"}}}

Written after every finished (task, seed) pair, atomically; a resumed run skips the pairs it holds and
refuses a file written with other settings, since resuming those would mix two experiments in one table.
"""
from __future__ import annotations

import json
import os


def partial_path(json_path: str) -> str:
  return json_path + '.partial'


def run_key(base: dict, planner: dict) -> dict:
  """What a partial file must share with this run to be resumed: the same episodes from the same models.
  base: experiments.evaluate's output header; planner: the resolved planner settings."""
  # A release is known by its checksum wherever it lies (a device copies it); a checkpoint by its path.
  models = {w: {k: m.get(k) for k in (('release_sha256',) if m.get('release_sha256') else ('source',))
                + ('step', 'params')}
            for w, m in base['models'].items()}
  key = {'method': base['method'], 'level': base['level'], 'preset': base['preset'],
         'episodes_per_task_seed': base['episodes_per_task_seed'], 'batch': base['batch'],
         'views': base['views'], 'compute_dtype': base['compute_dtype'], 'models': models, 'planner': planner,
         'benchmark_version': base.get('benchmark_version')}
  if base.get('decode_separation'):   # absent when off, so that files written before it still resume
    key['decode_separation'] = base['decode_separation']
  for k in ('decode_retry', 'decode_push_travel'):   # likewise
    if base.get(k):
      key[k] = base[k]
  return json.loads(json.dumps(key, default=float))


def save(path: str, key: dict, pairs: dict) -> None:
  """Through a temporary file and a rename: a run killed mid-write leaves the previous file whole."""
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    json.dump({'key': key, 'pairs': pairs}, f, default=float)
  os.replace(tmp, path)


def load(path: str, key: dict) -> dict:
  """{pair_key: pair} of a partial file written with `key`, or a ValueError naming what differs."""
  with open(path) as f:
    got = json.load(f)
  differs = sorted(k for k in set(key) | set(got['key']) if key.get(k) != got['key'].get(k))
  if differs:
    raise ValueError(f'--resume: {path} was written with other settings ({", ".join(differs)}: '
                     f'{[got["key"].get(k) for k in differs]} there, {[key.get(k) for k in differs]} now); '
                     'delete it or run without --resume')
  return got['pairs']


def devices_of(pairs: dict, keys) -> dict:
  """{device description: number of the given pairs it ran}; 'unrecorded' for pairs saved without one."""
  out = {}
  for k in keys:
    d = pairs[k].get('device', 'unrecorded')
    out[d] = out.get(d, 0) + 1
  return out
