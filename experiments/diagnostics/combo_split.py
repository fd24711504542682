"""L3-combo success split by the appended instruction: is it the stack or the rotate that fails?

  python -m experiments.diagnostics.combo_split EVAL.json [EVAL.json ...] [--labels a,b] [--records DIR] [--json OUT]

Each EVAL.json is an experiments.evaluate (or merge_evals) file at --level L3-combo. Per task and over
all tasks it prints each file's success rate (Wilson 95%) on the episodes whose prompt appends "then
stack" and on those that append "then rotate". The kind of each episode is re-drawn from its key
(cotdiff_jax/eval/combo_split.py): no episode is re-run, and no records are needed for evaluations that
hold per-episode successes (older ones need evaluate's --records DIR).
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('evals', nargs='+', help='experiments.evaluate --json files at L3-combo')
  ap.add_argument('--labels', default=None,
                  help="the table's names of the files, comma-separated (default: file names)")
  ap.add_argument('--records', action='append', default=[], help='per-episode records dir (evaluate --records)')
  ap.add_argument('--json', default=None, help='write the split here')
  args = ap.parse_args(argv)
  labels = ([x.strip() for x in args.labels.split(',')] if args.labels else
            [os.path.splitext(os.path.basename(p))[0] for p in args.evals])
  if len(labels) != len(args.evals) or not all(labels) or len(set(labels)) != len(labels):
    print(f'combo_split: --labels needs {len(args.evals)} distinct names, got {args.labels!r}', file=sys.stderr)
    return 2
  from cotdiff_jax.eval import combo_split
  results = {}
  for label, path in zip(labels, args.evals):
    with open(path) as f:
      doc = json.load(f)
    try:
      results[label] = combo_split.split(doc, args.records)
    except ValueError as e:
      print(f'combo_split: {path}: {e}', file=sys.stderr)
      return 2
  print(combo_split.markdown(results))
  if args.json:
    from experiments import cli
    cli.write_json(args.json, {'command': cli.command_line(), 'git_commit': cli.git_commit(),
                               'files': dict(zip(labels, args.evals)), 'split': results})
    print(f'wrote {args.json}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
