"""How often the paired-bootstrap intervals of experiments.fidelity / experiments.compare cover what they
claim to, on synthetic Gaussian features where the truth is known by simulation. A reference set t and
two 'planners' a = t + s_a e_a, b = t + s_b e_b (e correlated like t): the expected FID(a) - FID(b) at
this n is the mean over --truth_sets independent draws; each of --reps further draws gets its paired
interval (fid.fid_paired_difference) and its one-set interval (fid.fid_bootstrap) checked against it.

  python -m experiments.diagnostics.fid_interval_coverage --n 114 --d 768 --reps 40 --boot 200

Prints one row per (s_a, s_b) with the true spread of the estimate beside the interval's implied one
(width / 3.92) and both coverages, and writes them to --json.
"""
from __future__ import annotations

import argparse
import sys
import time


def coverage_row(rng, mix, n: int, sa: float, sb: float, reps: int, boot: int, truth_sets: int) -> dict:
  import numpy as np
  from cotdiff_jax.metrics import fid
  d = mix.shape[0]

  def draw():
    t = rng.normal(size=(n, d)) @ mix
    return t + sa * rng.normal(size=(n, d)) @ mix, t + sb * rng.normal(size=(n, d)) @ mix, t

  sets = [draw() for _ in range(truth_sets)]
  diffs = np.array([fid.fid_fast(a, t) - fid.fid_fast(b, t) for a, b, t in sets])
  ones = np.array([fid.fid_fast(a, t) for a, _, t in sets])
  covered_diff = covered_zero = covered_one = 0
  widths = []
  for r in range(reps):
    a, b, t = draw()
    pd = fid.fid_paired_difference(a, b, t, num_boot=boot, seed=r)
    covered_diff += pd['lo'] <= diffs.mean() <= pd['hi']
    covered_zero += pd['lo'] <= 0.0 <= pd['hi']
    widths.append((pd['hi'] - pd['lo']) / 3.92)
    one = fid.fid_bootstrap(a, t, num_boot=boot, seed=r)
    covered_one += one['fid_lo'] <= ones.mean() <= one['fid_hi']
  return dict(n=n, d=d, s_a=sa, s_b=sb, expected_difference=float(diffs.mean()), sd_difference=float(diffs.std()),
              interval_sd=float(np.mean(widths)), covers_expected=int(covered_diff), covers_zero=int(covered_zero),
              expected_fid_a=float(ones.mean()), sd_fid_a=float(ones.std()), one_set_covers=int(covered_one), reps=reps,
              boot=boot, truth_sets=truth_sets)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--n', type=int, default=114, help='pairs per set (fidelity rows have 114 at tiny scale)')
  ap.add_argument('--d', type=int, default=768, help='feature dimension (the tiny feature net: 768)')
  ap.add_argument('--reps', type=int, default=40, help='simulated experiments per row')
  ap.add_argument('--boot', type=int, default=200, help='bootstrap resamples per interval')
  ap.add_argument('--truth_sets', type=int, default=200, help='draws that estimate the expected value')
  ap.add_argument('--noise', default='0.5:0.5,0.5:0.6,0.5:0.8', help='s_a:s_b pairs, comma separated')
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--json', default=None)
  args = ap.parse_args(argv)
  for name in ('n', 'reps', 'boot', 'truth_sets'):
    if getattr(args, name) < (3 if name == 'n' else 1):
      print(f'fid_interval_coverage: --{name} must be positive (n >= 3), got {getattr(args, name)}', file=sys.stderr)
      return 2
  import numpy as np
  rng = np.random.default_rng(args.seed)
  # Decaying scales: features with a few strong directions and a long weak tail, like a trained net's.
  mix = rng.normal(size=(args.d, args.d)) / np.sqrt(args.d) * np.linspace(2.0, 0.1, args.d)
  rows = []
  print('| s_a | s_b | E[FID(a)-FID(b)] | its sd | interval width / 3.92 | paired covers E / covers 0 | '
        'one-set covers E[FID(a)] | seconds |')
  for pair in args.noise.split(','):
    sa, sb = (float(x) for x in pair.split(':'))
    t0 = time.time()
    r = coverage_row(rng, mix, args.n, sa, sb, args.reps, args.boot, args.truth_sets)
    rows.append(r)
    print(f"| {sa} | {sb} | {r['expected_difference']:+.3f} | {r['sd_difference']:.3f} | {r['interval_sd']:.3f} | "
          f"{r['covers_expected']}/{args.reps} / {r['covers_zero']}/{args.reps} | {r['one_set_covers']}/{args.reps} | "
          f'{time.time() - t0:.0f} |', flush=True)
  if args.json:
    from experiments import cli
    cli.write_json(args.json, dict(command=cli.command_line(), git_commit=cli.git_commit(), seed=args.seed, rows=rows))
    print(f'wrote {args.json}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
