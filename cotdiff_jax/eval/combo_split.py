"""L3-combo success split by the appended instruction (experiments.diagnostics.combo_split).

An L3-combo episode appends "then stack {a} on {b} ." or "then rotate {a} by {angle} degrees ." to its
base task's prompt (envs/tabletop/tasks/combo.py). Which of the two is a pure function of the episode's
key, so the per-episode successes an evaluation JSON already holds can be split by it afterwards,
without records and without re-running an episode: sampling a spec is all it takes.
"""
from __future__ import annotations

import functools

import jax
import numpy as np

from cotdiff_jax.eval import paired
from cotdiff_jax.metrics import stats
from envs import rollout
from envs.tabletop import config as envcfg
from envs.tabletop.tasks import combo, registry

LEVEL = 'L3-combo'
KINDS = ('stack', 'rotate')   # indexed by combo.STACK, combo.ROTATE
assert (combo.STACK, combo.ROTATE) == (0, 1)


@functools.lru_cache(maxsize=None)
def _kind_sampler(task: str, version: str | None):
  """jitted keys [N] -> combo kind [N], one compile per (task, version)."""
  cfg = envcfg.env_config(task, LEVEL)
  if version is not None:
    cfg.version = version
  t = registry.get_task(task, LEVEL)
  return jax.jit(jax.vmap(lambda k: t.sample(k, LEVEL, cfg).goal['combo_kind']))


def appended_kinds(task: str, seed: int, count: int, split: str = 'eval', version: str | None = None) -> np.ndarray:
  """int [count]: combo.STACK or combo.ROTATE for episodes 0..count-1 of (task, seed) at L3-combo."""
  keys = rollout.episode_keys(task, LEVEL, split, seed, 0, count)
  return np.asarray(_kind_sampler(task, version)(keys), np.int64)


def _cell(successes: int, episodes: int) -> dict:
  lo, hi = stats.wilson_interval(successes, episodes)
  return {'successes': successes, 'episodes': episodes,
          'rate': successes / episodes if episodes else float('nan'), 'low': lo, 'high': hi}


def split(doc: dict, record_dirs=()) -> dict:
  """{task or 'all': {'stack': cell, 'rotate': cell}} over the doc's (task, seed) pairs; a cell holds
  successes, episodes, rate and its Wilson 95% interval."""
  if doc.get('level') != LEVEL:
    raise ValueError(f"an evaluation at {LEVEL} is needed, this one is at {doc.get('level')!r}")
  counts: dict[str, np.ndarray] = {}
  for (task, seed), success in sorted(paired.per_episode(doc, record_dirs).items()):
    kinds = appended_kinds(task, seed, success.size, doc.get('split', 'eval'), doc.get('benchmark_version'))
    for name in (task, 'all'):
      c = counts.setdefault(name, np.zeros((len(KINDS), 2), np.int64))   # [kind, (successes, episodes)]
      for k in range(len(KINDS)):
        sel = kinds == k
        c[k] += (int(success[sel].sum()), int(sel.sum()))
  if not counts:
    raise ValueError('no outcome has per-episode successes (success_by_episode); give the run\'s --records dir')
  return {name: {KINDS[k]: _cell(int(c[k, 0]), int(c[k, 1])) for k in range(len(KINDS))}
          for name, c in counts.items()}


def markdown(results: dict) -> str:
  """One row per (task or 'all', evaluation label): success % with its interval per appended kind."""
  fmt = lambda c: (f"{100 * c['rate']:.1f} [{100 * c['low']:.1f}, {100 * c['high']:.1f}] "
                   f"({c['successes']}/{c['episodes']})" if c['episodes'] else '-')
  lines = ['| task | evaluation | then stack | then rotate |', '|---|---|---|---|']
  names = sorted({t for r in results.values() for t in r}, key=lambda t: (t == 'all', t))
  for t in names:
    for label, r in results.items():
      if t in r:
        lines.append(f"| {t} | {label} | {fmt(r[t]['stack'])} | {fmt(r[t]['rotate'])} |")
  return '\n'.join(lines)
