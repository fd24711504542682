"""Success aggregation: per task, per family (rearrange, reasoning, constraints) and overall.

Input: one outcome per (task, seed) (`outcome_of(arrays, task, seed)`), so aggregation runs on saved
records as well as on fresh evaluations. Per task: the mean and sample std over seeds of the seed's
success rate, and a Wilson 95% interval of all its episodes pooled. Per family / overall: a seed's rate
is the mean of its tasks' rates (every task weighs the same, as in the paper's family averages); the
Wilson interval pools the family's episodes. Clipped fraction = clipped actions / executed actions;
reach error = mean over valid steps with a known target (None = n/a). Milestones = the task's
sub-goals an episode met at best (TabletopEnv.milestones): their share of all sub-goals, and how many
episodes got to k of them (which half of a two-phase task fails); None for outcomes saved before
records had them.
"""
from __future__ import annotations

import math

import numpy as np

from cotdiff_jax.metrics import stats
from envs.tabletop import config as envcfg

FAMILIES = envcfg.FAMILIES + ('overall',)


def success_string(success) -> str:
  """'0'/'1' per episode, in episode order: what a paired comparison of two methods on the same
  episodes needs (experiments.compare), at one character an episode in the JSON."""
  return ''.join('1' if s else '0' for s in np.asarray(success, bool).reshape(-1))


def success_array(string: str) -> np.ndarray:
  """bool [episodes] of a success_string."""
  return np.array([c == '1' for c in string], bool)


def outcome_of(arrays: dict, task: str, seed: int) -> dict:
  valid = np.asarray(arrays['valid'], bool)
  reach = np.asarray(arrays['reach_error'], np.float64)[valid]
  reach = reach[np.isfinite(reach)]
  return {'task': task, 'seed': int(seed), 'episodes': int(arrays['success'].shape[0]),
          'successes': int(np.asarray(arrays['success']).sum()),
          'success_by_episode': success_string(arrays['success']),
          'actions': int(valid.sum()), 'clipped': int(np.asarray(arrays['clipped'])[valid].sum()),
          'reach_sum': float(reach.sum()), 'reach_count': int(reach.size), **milestones_of(arrays)}


def milestones_of(arrays: dict) -> dict:
  """{'milestones_reached', 'milestones_total', 'milestones_hist'} of a record, or {} without them.
  hist[k] = episodes whose best count of met sub-goals was k."""
  if 'milestones' not in arrays:
    return {}
  best = np.asarray(arrays['milestones']).max(1)
  total = np.asarray(arrays['milestones_total'])
  return {'milestones_reached': int(best.sum()), 'milestones_total': int(total.sum()),
          'milestones_hist': np.bincount(best, minlength=int(total.max(initial=0)) + 1).tolist()}


def _milestone_block(outcomes: list[dict], per_task: bool) -> dict:
  """The share of sub-goals met; the histogram only for one task (tasks count different things)."""
  if not outcomes or any('milestones_total' not in o for o in outcomes):
    return {'milestones': None, 'milestones_hist': None}
  total = sum(o['milestones_total'] for o in outcomes)
  hist = np.zeros(max(len(o['milestones_hist']) for o in outcomes), np.int64)
  for o in outcomes:
    hist[:len(o['milestones_hist'])] += o['milestones_hist']
  return {'milestones': sum(o['milestones_reached'] for o in outcomes) / total if total else None,
          'milestones_hist': hist.tolist() if per_task else None}


def _block(outcomes: list[dict], tasks: list[str]) -> dict:
  seeds = sorted({o['seed'] for o in outcomes})
  by = {(o['task'], o['seed']): o for o in outcomes}
  rates = []
  for s in seeds:
    per_task = [by[(t, s)]['successes'] / by[(t, s)]['episodes'] for t in tasks if (t, s) in by]
    if per_task:
      rates.append(float(np.mean(per_task)))
  succ = sum(o['successes'] for o in outcomes)
  n = sum(o['episodes'] for o in outcomes)
  mean, std = stats.mean_std(rates)
  low, high = stats.wilson_interval(succ, n)
  actions = sum(o['actions'] for o in outcomes)
  rc = sum(o['reach_count'] for o in outcomes)
  return {
      'mean': mean, 'std': None if math.isnan(std) else std, 'seeds': len(rates), 'per_seed': rates,
      'episodes': n, 'successes': succ, 'wilson_low': low, 'wilson_high': high,
      'clipped_fraction': (sum(o['clipped'] for o in outcomes) / actions) if actions else None,
      'reach_error': (sum(o['reach_sum'] for o in outcomes) / rc) if rc else None,
      **_milestone_block(outcomes, per_task=len(tasks) == 1),
      'tasks': list(tasks),
  }


def summarize(outcomes: list[dict]) -> dict:
  """{'tasks': {task: block}, 'families': {family|'overall': block}} (families without tasks omitted)."""
  if not outcomes:
    raise ValueError('no outcomes to summarize')
  tasks = sorted({o['task'] for o in outcomes}, key=lambda t: envcfg.TASKS.index(t))
  out = {'tasks': {}, 'families': {}}
  for t in tasks:
    out['tasks'][t] = _block([o for o in outcomes if o['task'] == t], [t])
  for fam in FAMILIES:
    ft = [t for t in tasks if fam == 'overall' or envcfg.FAMILY_OF_TASK[t] == fam]
    if ft:
      out['families'][fam] = _block([o for o in outcomes if o['task'] in ft], ft)
  return out


def milestone_lines(summary: dict) -> list[str]:
  """One line per task: the share of its sub-goals met, and episodes by how many they met at best."""
  out = []
  for task, b in summary['tasks'].items():
    if b.get('milestones') is not None:
      counts = ', '.join(f'{k}: {n}' for k, n in enumerate(b['milestones_hist']))
      out.append(f'milestones {task}: {100 * b["milestones"]:.1f}% of sub-goals met; episodes by sub-goals '
                 f'met at best {{{counts}}}')
  return out


def _fmt(b: dict) -> str:
  std = f' ± {100 * b["std"]:.1f}' if b['std'] is not None else ''
  return f'{100 * b["mean"]:.1f}{std} [{100 * b["wilson_low"]:.0f}, {100 * b["wilson_high"]:.0f}]'


def markdown(rows: dict) -> str:
  """rows: {method: summary} -> a markdown table of success % (mean ± std over seeds [Wilson 95%])."""
  cols = []
  for s in rows.values():
    for k in list(s['tasks']) + list(s['families']):
      if k not in cols:
        cols.append(k)
  head = '| method | ' + ' | '.join(cols) + ' | clipped | reach err (m) |'
  lines = [head, '|' + '---|' * (len(cols) + 3)]
  for name, s in rows.items():
    cells = []
    for c in cols:
      b = s['tasks'].get(c) or s['families'].get(c)
      cells.append(_fmt(b) if b else '')
    ov = s['families']['overall']
    clip = f'{100 * ov["clipped_fraction"]:.1f}%' if ov['clipped_fraction'] is not None else 'n/a'
    reach = f'{ov["reach_error"]:.3f}' if ov['reach_error'] is not None else 'n/a'
    lines.append(f'| {name} | ' + ' | '.join(cells) + f' | {clip} | {reach} |')
  return '\n'.join(lines)
