"""Paired comparison of two methods on the same episodes.

  python -m experiments.compare A.json B.json [--records DIR ...] [--labels A,B] [--json OUT]

A and B are experiments.evaluate (or merge_evals) JSON files of the same level, benchmark version, split
and episodes per (task, seed); the (task, seed) pairs both have are compared episode by episode
(cotdiff_jax/eval/paired.py): per task, per family and overall, each method's success rate, A - B with
a 95% interval, the episodes only one of them solved and the exact McNemar p-value. Evaluations written
before per-episode successes were saved need their per-episode records (`evaluate --records DIR`).
"""
from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('a', help='experiments.evaluate --json file (method A)')
  ap.add_argument('b', help='experiments.evaluate --json file (method B)')
  ap.add_argument('--records', action='append', default=[],
                  help='a per-episode records dir (evaluate --records) for outcomes without per-episode successes')
  ap.add_argument('--labels', default=None, metavar='A,B',
                  help="the table's names of A and B (default: the methods, or the file names when both "
                       'are one method)')
  ap.add_argument('--json', default=None, help='write the comparison here')
  args = ap.parse_args(argv)
  from cotdiff_jax.eval import paired
  docs = []
  for p in (args.a, args.b):
    with open(p) as f:
      docs.append(json.load(f))
  labels = None
  if args.labels is not None:
    labels = tuple(x.strip() for x in args.labels.split(','))
    if len(labels) != 2 or not all(labels):
      print(f'compare: --labels must be two names separated by a comma, got {args.labels!r}', file=sys.stderr)
      return 2
  try:
    result = paired.compare(docs[0], docs[1], (args.a, args.b), args.records, labels)
  except ValueError as e:
    print(f'compare: {e}', file=sys.stderr)
    return 2
  print(paired.markdown(result))
  if result['unpaired']:
    print(f'not compared (in one file only, or no per-episode successes): {", ".join(result["unpaired"])}')
  if args.json:
    from experiments import cli
    result['command'] = cli.command_line()
    result['git_commit'] = cli.git_commit()
    cli.write_json(args.json, result)
    print(f'wrote {args.json}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
