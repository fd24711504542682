"""Paired comparison of two methods on the same episodes.

  python -m experiments.compare A.json B.json [--records DIR ...] [--labels A,B] [--json OUT] [--png FIG]

A and B are experiments.evaluate (or merge_evals) JSON files of the same level, benchmark version, split
and episodes per (task, seed); the (task, seed) pairs both have are compared episode by episode
(cotdiff_jax/eval/paired.py): per task, per family and overall, each method's success rate, A - B with
a 95% interval, the episodes only one of them solved and the exact McNemar p-value; --png draws those
differences as a forest plot (needs opencv-python-headless). Evaluations written
before per-episode successes were saved need their per-episode records (`evaluate --records DIR`).

  python -m experiments.compare A.npz B.npz [--labels A,B] [--boot N] [--json OUT]

A and B are experiments.fidelity --features_out files of the same episodes and feature net: per family
and mode, each planner's FID and FID(A) - FID(B) with a 95% interval from resampling the (subgoal, true
keyframe) pairs, the same pairs for both (cotdiff_jax/metrics/fid.py, fid_paired_difference).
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
  ap.add_argument('--png', default=None, help='draw the paired differences here (a forest plot; '
                                               'success comparisons only; needs opencv-python-headless)')
  ap.add_argument('--boot', type=int, default=1000, help='bootstrap resamples of a FID comparison (.npz inputs)')
  args = ap.parse_args(argv)
  labels = None
  if args.labels is not None:
    labels = tuple(x.strip() for x in args.labels.split(','))
    if len(labels) != 2 or not all(labels):
      print(f'compare: --labels must be two names separated by a comma, got {args.labels!r}', file=sys.stderr)
      return 2
  if args.a.endswith('.npz') or args.b.endswith('.npz'):
    return _compare_fid(args, labels)
  from cotdiff_jax.eval import paired
  docs = []
  for p in (args.a, args.b):
    try:
      with open(p) as f:
        docs.append(json.load(f))
    except (OSError, json.JSONDecodeError) as e:
      print(f'compare: cannot read the evaluation JSON {p}: {e}', file=sys.stderr)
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
  if args.png:
    from envs.tabletop import render
    from experiments import report
    render.write_png(args.png, report.paired_figure(result))
    print(f'wrote {args.png}')
  return 0


def _compare_fid(args, labels) -> int:
  from cotdiff_jax.metrics import fid
  if not (args.a.endswith('.npz') and args.b.endswith('.npz')):
    print('compare: a FID comparison needs two experiments.fidelity --features_out .npz files', file=sys.stderr)
    return 2
  if args.png:
    print('compare: --png draws success comparisons (.json inputs) only', file=sys.stderr)
    return 2
  if args.boot < 100:
    print(f'compare: --boot must be >= 100 for a 95% interval, got {args.boot}', file=sys.stderr)
    return 2
  (sa, ma), (sb, mb) = fid.load_features(args.a), fid.load_features(args.b)
  la, lb = labels or (ma.get('label') or args.a, mb.get('label') or args.b)
  try:
    result = fid.compare_feature_files(sa, ma, sb, mb, num_boot=args.boot)
  except ValueError as e:
    print(f'compare: {e}', file=sys.stderr)
    return 2
  print(f"| family | mode | FID {la} | FID {lb} | {la} - {lb} [95%] | bootstrap p | pairs |   features: {ma.get('features')}")
  print('|---|---|---|---|---|---|---|')
  for r in result['rows']:
    print(f"| {r['family']} | {r['mode']} | {r['fid_a']:.3f} | {r['fid_b']:.3f} | {r['difference']:+.3f} "
          f"[{r['lo']:+.3f}, {r['hi']:+.3f}] | {_p_text(r['p_boot'], args.boot)} | {r['n_pairs']} |")
  print(f'{args.boot} paired resamples of the pairs, seed 0')
  if result['unpaired']:
    print(f'not compared (in one file only): {", ".join(result["unpaired"])}')
  if args.json:
    from experiments import cli
    result.update(labels=[la, lb], files=[args.a, args.b], command=cli.command_line(), git_commit=cli.git_commit())
    cli.write_json(args.json, result)
    print(f'wrote {args.json}')
  return 0


def _p_text(p: float, boot: int) -> str:
  """A bootstrap p resolves only to 2 / boot: none of the resampled differences crossed 0 prints as a bound."""
  return f'< {2.0 / boot:.2g}' if p == 0 else f'{p:.3g}'


if __name__ == '__main__':
  sys.exit(main())
