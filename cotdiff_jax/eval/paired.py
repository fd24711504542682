"""Paired comparison of two evaluations on the same episodes (experiments.compare).

Two methods evaluated at the same (task, eval seed, level, benchmark version, episodes) played the same
episodes, since an episode is a pure function of its key. Comparing them episode by episode is far
tighter than comparing two Wilson intervals: only the episodes that one method solves and the other
does not carry information about the difference (McNemar). Per task, per family and overall the
episodes of every shared (task, seed) pair are pooled; with the same number of episodes per task, the
pooled rate is evaluate's mean of task rates.

An outcome's per-episode successes come from its `success_by_episode` string (evaluations since
session 24), else from the per-episode records of `--records` dirs (checked against the outcome's
success count, so a record of another run is refused).
"""
from __future__ import annotations

import os

import numpy as np

from cotdiff_jax.eval import records, tables
from cotdiff_jax.metrics import stats
from envs.tabletop import config as envcfg

# What must be equal for two evaluations to have played the same episodes.
SAME_EPISODES = ('level', 'benchmark_version', 'split', 'episodes_per_task_seed')


def check_same_episodes(a: dict, b: dict, names=('A', 'B')) -> None:
  for k in SAME_EPISODES:
    if a.get(k) != b.get(k):
      raise ValueError(f'{names[1]}: {k} is {b.get(k)!r}, but {names[0]} has {a.get(k)!r}: not the same episodes')


def _record_successes(doc: dict, o: dict, dirs) -> tuple[np.ndarray, str] | None:
  name = records.record_name(doc['method'], o['task'], doc['level'], int(o['seed']))
  for d in dirs:
    if os.path.isfile(os.path.join(d, name + '.npz')):
      arrays, _ = records.load_records(d, name)
      return np.asarray(arrays['success'], bool).reshape(-1), f'{os.path.join(d, name)} (a record of another run?)'
  return None


def per_episode(doc: dict, dirs=()) -> dict:
  """{(task, seed): bool [episodes]} of every outcome whose per-episode successes are known."""
  out = {}
  for o in doc['outcomes']:
    key = (o['task'], int(o['seed']))
    if o.get('success_by_episode'):
      found = tables.success_array(o['success_by_episode']), f'{key}: success_by_episode'
    else:
      found = _record_successes(doc, o, dirs)
    if found is None:
      continue
    s, where = found
    if s.size != o['episodes'] or int(s.sum()) != o['successes']:
      raise ValueError(f'{where}: {int(s.sum())} of {s.size} successes, but the evaluation has '
                       f'{o["successes"]} of {o["episodes"]}')
    out[key] = s
  return out


def _counts(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict:
  a = np.concatenate([p[0] for p in pairs])
  b = np.concatenate([p[1] for p in pairs])
  only_a, only_b, n = int((a & ~b).sum()), int((~a & b).sum()), int(a.size)
  d, low, high = stats.paired_difference(only_a, only_b, n)
  return {'episodes': n, 'a_successes': int(a.sum()), 'b_successes': int(b.sum()), 'only_a': only_a,
          'only_b': only_b, 'difference': d, 'difference_low': low, 'difference_high': high,
          'mcnemar_p': stats.mcnemar_exact(only_a, only_b)}


def default_labels(a: dict, b: dict, names=('A', 'B')) -> tuple[str, str]:
  """The methods' names, or the files' names when both are one method (two models of a method, an
  ablation), so that the table's columns can be told apart."""
  if a['method'] != b['method']:
    return a['method'], b['method']
  stems = tuple(os.path.splitext(os.path.basename(n))[0] for n in names)
  return stems if stems[0] != stems[1] else ('A', 'B')


def compare(a: dict, b: dict, names=('A', 'B'), record_dirs=(), labels=None) -> dict:
  """Per task, family and overall: paired counts, A - B with a 95% interval, exact McNemar p. labels:
  the two columns' names (default_labels when None)."""
  check_same_episodes(a, b, names)
  ea, eb = per_episode(a, record_dirs), per_episode(b, record_dirs)
  shared = sorted(set(ea) & set(eb), key=lambda k: (envcfg.TASKS.index(k[0]), k[1]))
  unpaired = sorted((set((o['task'], int(o['seed'])) for o in a['outcomes'])
                     | set((o['task'], int(o['seed'])) for o in b['outcomes'])) - set(shared))
  if not shared:
    raise ValueError('no (task, seed) pair has per-episode successes in both evaluations (evaluate since '
                     'session 24 writes them; older ones need --records)')
  # Tasks and families apart: 'rearrange' names both a task and its family.
  by_task, by_family = {}, {}
  for key in shared:
    task = key[0]
    by_task.setdefault(task, []).append((ea[key], eb[key]))
    for f in (envcfg.FAMILY_OF_TASK[task], 'overall'):
      by_family.setdefault(f, []).append((ea[key], eb[key]))
  families = [f for f in envcfg.FAMILIES if f in by_family] + ['overall']
  la, lb = labels or default_labels(a, b, names)
  if la == lb:
    raise ValueError(f'the two columns need different labels, got {la!r} twice')
  return {'a': {'file': names[0], 'method': a['method'], 'label': la},
          'b': {'file': names[1], 'method': b['method'], 'label': lb},
          **{k: a.get(k) for k in SAME_EPISODES},
          'pairs': [f'{t}/s{s}' for t, s in shared], 'unpaired': [f'{t}/s{s}' for t, s in unpaired],
          'tasks': {t: _counts(by_task[t]) for t in envcfg.TASKS if t in by_task},
          'families': {f: _counts(by_family[f]) for f in families}}


def labels(result: dict) -> tuple[str, str]:
  """The names of A and B: as told (--labels, or file names), else the methods."""
  return tuple(result[k]['label'] if 'label' in result[k] else result[k]['method'] for k in ('a', 'b'))


def rows(result: dict) -> list[tuple[str, dict, bool]]:
  """(name, counts, is_family) of every compared task, then of every family: the order tables and
  figures show them in."""
  return ([(t, r, False) for t, r in result['tasks'].items()] +
          [(f, r, True) for f, r in result['families'].items()])


def markdown(result: dict) -> str:
  a, b = labels(result)
  lines = [f'| task / family | episodes | {a} | {b} | {a} - {b} (points, 95%) | only {a} | only {b} | McNemar p |',
           '|---|---|---|---|---|---|---|---|']
  for name, r, family in rows(result):
    g = f'**{name}**' if family else name
    n = r['episodes']
    lines.append(f'| {g} | {n} | {100 * r["a_successes"] / n:.1f} | {100 * r["b_successes"] / n:.1f} | '
                 f'{100 * r["difference"]:+.1f} [{100 * r["difference_low"]:+.1f}, {100 * r["difference_high"]:+.1f}] | '
                 f'{r["only_a"]} | {r["only_b"]} | {r["mcnemar_p"]:.2g} |')
  return '\n'.join(lines)
