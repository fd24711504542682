"""One evaluation JSON from several that ran different tasks or seeds of the same row.

  python -m experiments.merge_evals A.json B.json [...] --out ROW.json [--allow decode_push_travel] [--per_family]
      [--seeds 0]
  python -m experiments.merge_evals EVAL.json.partial [...] --out ROW.json

A row of the results tables is one method, level, benchmark version, eval seeds and weights over
every task. When its tasks or its eval seeds were evaluated in separate runs (the sweeps on one day,
the pick-place tasks on another; seed 2 after seeds 0 and 1), this writes the JSON that
experiments.report reads as one row: the (task, seed) outcomes are concatenated and the summary (per
task, per family, overall, Wilson intervals) is recomputed from them exactly as experiments.evaluate
computes it.

An input ending in .partial is the partial file of an interrupted evaluate --resume run that will not be
resumed (cotdiff_jax/eval/partial.py, as_evaluation): its tasks finished at every seed it ran count as an
evaluation of them, and one such file alone is enough.

Refused, with the differing field named: inputs that differ in anything that changes what a success
means (see MUST_MATCH; the weights are compared by their release sha256 and step), that share a
(task, seed) pair, or that leave a hole in the grid of tasks x eval seeds. --allow FIELD accepts a
difference in a decoding setting that the user knows does not act on the other file's tasks (e.g.
decode_push_travel between pick-place tasks and pushes); the merged JSON keeps every input's value per
task in `merged_from`, and the field itself becomes the list of distinct values.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

# What must be equal for outcomes of two runs to be one row.
MUST_MATCH = ('method', 'level', 'benchmark_version', 'split', 'preset',
              'episodes_per_task_seed', 'views', 'planner', 'compute_dtype', 'decode_separation',
              'decode_retry', 'decode_push_travel')
# Fields a merge may let differ (--allow): decoding rules whose effect is confined to some tasks.
ALLOWABLE = ('decode_separation', 'decode_retry', 'decode_push_travel')
# Per-run facts that do not define the row; kept per input in merged_from.
PER_RUN = ('git_commit', 'command', 'device', 'batch', 'episodes_per_second', 'plan_step_seconds', 'timing')


def _tree_key(m: dict) -> tuple:
  """What identifies one tree's weights in an evaluation's provenance."""
  return m.get('release_sha256'), m.get('step'), m.get('source') if m.get('source') == 'fresh' else None


def _weights_key(doc: dict) -> dict:
  return {tree: _tree_key(m) for tree, m in (doc.get('models') or {}).items()}


def _declared_seeds(docs: list[dict]) -> list[int]:
  return sorted({int(x) for d in docs for x in d.get('eval_seeds', [])})


def families_of(doc: dict) -> tuple[str, ...]:
  from envs.tabletop import config as envcfg
  return tuple(sorted({envcfg.FAMILY_OF_TASK[t] for t in doc['tasks']}, key=envcfg.FAMILIES.index))


def _check_per_family_weights(docs: list[dict], names: list[str]) -> None:
  owner = {}    # family -> (weights, name) of the first input that plays it
  for doc, name in zip(docs, names):
    for fam in families_of(doc):
      if fam in owner and owner[fam][0] != _weights_key(doc):
        raise ValueError(f'{name}: family {fam} is also played by other weights in {owner[fam][1]}; '
                         'per-family rows need one set of weights per family')
      owner.setdefault(fam, (_weights_key(doc), name))


def check_mergeable(docs: list[dict], names: list[str], allow=(), per_family: bool = False) -> None:
  bad_allow = sorted(set(allow) - set(ALLOWABLE))
  if bad_allow:
    raise ValueError(f'--allow {",".join(bad_allow)}: only {", ".join(ALLOWABLE)} may differ')
  first = docs[0]
  for doc, name in zip(docs[1:], names[1:]):
    for k in MUST_MATCH:
      if k not in allow and doc.get(k) != first.get(k):
        raise ValueError(f'{name}: {k} is {doc.get(k)!r}, but {names[0]} has {first.get(k)!r}'
                         + (f' (pass --allow {k} if it does not act on the other tasks)' if k in ALLOWABLE else ''))
    if not per_family and _weights_key(doc) != _weights_key(first):
      raise ValueError(f'{name}: other weights than {names[0]} (release sha256 / step per tree: '
                       f'{_weights_key(doc)} vs {_weights_key(first)})')
  seen = {}
  for doc, name in zip(docs, names):
    for o in doc['outcomes']:
      pair = (o['task'], int(o['seed']))
      if pair in seen:
        raise ValueError(f'{name}: (task {pair[0]}, seed {pair[1]}) is also in {seen[pair]}')
      seen[pair] = name
  # Inputs may split a row by seed as well as by task, but the row is a full grid: every task at every seed.
  seeds = _declared_seeds(docs)
  for task in sorted({t for d in docs for t in d['tasks']}):
    missing = [x for x in seeds if (task, x) not in seen]
    if missing:
      raise ValueError(f'eval_seeds: task {task} has no outcome at seed(s) {missing} in any input, but the '
                       f'inputs together declare seeds {seeds}; a row needs every task at every seed')
  if per_family:
    _check_per_family_weights(docs, names)


def _per_family_models(docs: list[dict], names: list[str]) -> tuple[dict, dict, dict]:
  """models and train seeds keyed '<families>/<tree>', one entry per distinct weights (a tree two families
  share is listed once, under both names), and family -> the files that play it."""
  from envs.tabletop import config as envcfg
  fams_of, model_of, seeds_of, owner = {}, {}, {}, {}
  for doc, name in zip(docs, names):
    for tree, m in (doc.get('models') or {}).items():
      key = (tree,) + _tree_key(m)
      fams_of.setdefault(key, set()).update(families_of(doc))
      model_of.setdefault(key, m)
      seeds_of.setdefault(key, (doc.get('train_seeds') or {}).get(tree))
    for f in families_of(doc):
      owner.setdefault(f, []).append(os.path.basename(name))
  label = lambda key: '+'.join(sorted(fams_of[key], key=envcfg.FAMILIES.index)) + '/' + key[0]
  models = {label(k): m for k, m in model_of.items()}
  seeds = {label(k): v for k, v in seeds_of.items() if v is not None}
  return models, seeds, owner


def keep_seeds(doc: dict, seeds, name: str) -> dict:
  """doc with only the outcomes of these eval seeds (each must be one of doc's)."""
  missing = sorted(set(seeds) - {int(x) for x in doc.get('eval_seeds', [])})
  if missing:
    raise ValueError(f'{name}: --seeds {missing} not among its eval_seeds {doc.get("eval_seeds")}')
  return dict(doc, outcomes=[o for o in doc['outcomes'] if int(o['seed']) in seeds], eval_seeds=sorted(seeds),
              seeds_dropped=sorted({int(x) for x in doc['eval_seeds']} - set(seeds)))


def merge(docs: list[dict], names: list[str], allow=(), per_family: bool = False, seeds=None) -> dict:
  from cotdiff_jax.eval import tables
  from envs.tabletop import config as envcfg
  for doc, name in zip(docs, names):
    if 'outcomes' not in doc or 'method' not in doc:
      raise ValueError(f'{name}: not an experiments.evaluate --json file (no outcomes / method)')
  if seeds is not None:
    docs = [keep_seeds(d, [int(x) for x in seeds], n) for d, n in zip(docs, names)]
  check_mergeable(docs, names, allow, per_family)
  out = {k: v for k, v in docs[0].items() if k not in PER_RUN}
  if per_family:
    out['models'], out['train_seeds'], out['per_family'] = _per_family_models(docs, names)
  out['eval_seeds'] = _declared_seeds(docs)
  out['outcomes'] = [o for d in docs for o in d['outcomes']]
  out['summary'] = tables.summarize(out['outcomes'])
  out['tasks'] = sorted({t for d in docs for t in d['tasks']}, key=envcfg.TASKS.index)
  failures = {}
  for d in docs:
    for k, v in (d.get('failures') or {}).items():
      failures[k] = failures.get(k, 0) + int(v)
  # evaluate tallies failures over all its seeds: those of a slice of seeds are unknown
  out['failures'] = failures if seeds is None else None
  pair_devices = {}
  for d in docs:
    pair_devices.update(d.get('pair_devices') or {})
  if pair_devices:
    out['pair_devices'] = pair_devices
  for k in allow:
    values = []
    for d in docs:
      if d.get(k) not in values:
        values.append(d.get(k))
    out[k] = values if len(values) > 1 else values[0]
  out['merged_from'] = [dict({k: d.get(k) for k in PER_RUN + tuple(allow) + ('seeds_dropped',) if k in d},
                             file=os.path.basename(n), tasks=d['tasks']) for d, n in zip(docs, names)]
  out['git_commit'] = '+'.join(dict.fromkeys(str(d.get('git_commit')) for d in docs))
  out['command'] = ('python -m experiments.merge_evals ' + ' '.join(os.path.basename(n) for n in names)
                    + ''.join(f' --allow {k}' for k in allow) + (' --per_family' if per_family else '')
                    + (f" --seeds {','.join(map(str, seeds))}" if seeds is not None else '')
                    + ' (each input\'s command: merged_from)')
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('inputs', nargs='+', help='experiments.evaluate --json files (or their .partial files)')
  ap.add_argument('--out', required=True)
  ap.add_argument('--allow', action='append', default=[], help=f'a field that may differ: {", ".join(ALLOWABLE)}')
  ap.add_argument('--seeds', default=None, help='comma list: keep only these eval seeds of every input')
  ap.add_argument('--per_family', action='store_true',
                  help='inputs may hold different weights, one set per task family (models keyed family/tree)')
  args = ap.parse_args(argv)
  if len(args.inputs) < 2 and not args.inputs[0].endswith('.partial'):
    print('give at least two evaluation JSONs to merge (or one .partial file)', file=sys.stderr)
    return 2
  if os.path.abspath(args.out) in {os.path.abspath(p) for p in args.inputs}:
    print(f'--out {args.out} is one of the inputs; write the merged row to a new file', file=sys.stderr)
    return 2
  from cotdiff_jax.eval import partial
  docs = []
  try:
    for p in args.inputs:
      if p.endswith('.partial'):
        docs.append(partial.as_evaluation(p))
        if docs[-1]['pairs_dropped']:
          print(f"{p}: pairs without every seed left out: {', '.join(docs[-1]['pairs_dropped'])}")
      else:
        with open(p) as f:
          docs.append(json.load(f))
  except (OSError, json.JSONDecodeError, ValueError) as e:
    print(f'merge_evals: cannot read {p}: {e}', file=sys.stderr)
    return 2
  try:
    seeds = [int(x) for x in args.seeds.split(',')] if args.seeds else None
    merged = merge(docs, args.inputs, args.allow, args.per_family, seeds)
  except ValueError as e:
    print(f'merge_evals: {e}', file=sys.stderr)
    return 2
  from experiments import cli
  cli.write_json(args.out, merged)
  ov = merged['summary']['families']['overall']
  print(f"wrote {args.out}: {merged['method']} {merged['level']}, {len(merged['tasks'])} tasks, "
        f"overall {100 * ov['mean']:.1f} [{100 * ov['wilson_low']:.1f}, {100 * ov['wilson_high']:.1f}] "
        f"over {ov['episodes']} episodes")
  return 0


if __name__ == '__main__':
  sys.exit(main())
