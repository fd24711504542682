"""The partial file of an interrupted evaluation (experiments.evaluate --resume; docs/evaluation.md).

  <json>.partial = {"key": run_key(...),
                    "pairs": {"<task>/s<seed>": {"outcome", "timing", "failures", "device"}}}

Written after every finished (task, seed) pair, atomically; a resumed run skips the pairs it holds and
refuses a file written with other settings, since resuming those would mix two experiments in one table.
When the run cannot be resumed (a device call's time ran out and the machine is gone), as_evaluation
makes the evaluation JSON of what it finished (experiments.merge_evals FILE.partial --out FILE.json).
"""
from __future__ import annotations

import json
import os


def partial_path(json_path: str) -> str:
  return json_path + '.partial'


def finished_without_partial(json_path: str) -> bool:
  """Whether json_path is a finished evaluation with nothing to resume: a finished run removes its
  partial file, so --resume over it would run every pair again and overwrite it."""
  return os.path.exists(json_path) and not os.path.exists(partial_path(json_path))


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
  for k in DECODING_OFF_WHEN_ABSENT:   # absent when off, so that files written before each existed still resume
    if base.get(k):
      key[k] = base[k]
  return json.loads(json.dumps(key, default=float))


# Decoding settings (m) that run_key leaves out when 0, which is also what a run did before each existed.
DECODING_OFF_WHEN_ABSENT = ('decode_separation', 'decode_retry', 'decode_push_travel')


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


def pairs_outside(pairs: dict, tasks, seeds) -> list[str]:
  """The keys of `pairs` (a partial file's) beyond tasks x seeds: what a row of those leaves out, or the
  pairs of an earlier run over more tasks or seeds, which a resumed run over fewer must not delete."""
  from cotdiff_jax import eval as evallib
  return sorted(set(pairs) - {evallib.pair_key(t, x) for t in tasks for x in seeds})


def devices_of(pairs: dict, keys) -> dict:
  """{device description: number of the given pairs it ran}; 'unrecorded' for pairs saved without one."""
  out = {}
  for k in keys:
    d = pairs[k].get('device', 'unrecorded')
    out[d] = out.get(d, 0) + 1
  return out


def as_evaluation(path: str) -> dict:
  """The experiments.evaluate JSON of the pairs a partial file holds, for a run that will not be resumed:
  every task that has all the eval seeds of the file (the seeds any of its pairs ran; a results row is a
  full grid), the others listed in 'pairs_dropped'. Its header is the file's key, so it carries no
  command or commit ('from_partial' names the file): say in the results which run wrote it."""
  from cotdiff_jax import eval as evallib
  with open(path) as f:
    got = json.load(f)
  pairs = got['pairs']
  outcomes = [p['outcome'] for p in pairs.values()]
  tasks = list(dict.fromkeys(o['task'] for o in outcomes))
  seeds = sorted({int(o['seed']) for o in outcomes})
  whole = [t for t in tasks if all(evallib.pair_key(t, x) in pairs for x in seeds)]
  if not whole:
    raise ValueError(f'{path}: no task has all of the eval seeds {seeds} its pairs ran')
  keys = [evallib.pair_key(t, x) for t in whole for x in seeds]
  # A setting left out of the key was 0: say so, as a finished run's JSON does, so that the two merge.
  off = {k: 0.0 for k in DECODING_OFF_WHEN_ABSENT if k not in got['key']}
  return {**off, **got['key'], 'split': 'eval', 'tasks': whole, 'eval_seeds': seeds, 'from_partial': path,
          'pairs_dropped': pairs_outside(pairs, whole, seeds), 'pair_devices': devices_of(pairs, keys),
          **evallib.combine_pairs(pairs, whole, seeds)}
