"""Where a profiled update's time goes, from a trace and HLO that `experiments.bench_train --profile`
wrote (on a device machine, say, and brought back): the same summary bench_train puts in its JSON,
recomputed by this checkout's code.

  python -m experiments.diagnostics.profile_summary TRACE.json.gz HLO.txt.gz --bench BENCH.json --json OUT

--bench: the bench_train JSON of the run (its profile's steps and wall time per step, and its
provenance, which OUT keeps under 'profiled_by'); without it give --steps and --wall_ms.
"""
from __future__ import annotations

import argparse
import gzip
import json
import sys


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('trace')
  ap.add_argument('hlo')
  ap.add_argument('--bench', help='the bench_train JSON of the run (steps, wall time, provenance)')
  ap.add_argument('--stage', default='diffusion')
  ap.add_argument('--steps', type=int)
  ap.add_argument('--wall_ms', type=float, help='wall time per profiled step')
  ap.add_argument('--json')
  a = ap.parse_args(argv)
  from cotdiff_jax.train import profile
  from experiments import cli
  profiled_by = None
  steps, wall_ms = a.steps, a.wall_ms
  if a.bench:
    with open(a.bench) as f:
      bench = json.load(f)
    rows = [r for r in bench['stages'] if r['stage'] == a.stage and 'profile' in r]
    if not rows:
      sys.exit(f'{a.bench} has no profiled stage {a.stage!r}')
    steps = steps or rows[0]['profile']['steps']
    wall_ms = wall_ms or 1e3 * rows[0]['profile']['wall_s_per_step']
    profiled_by = {k: bench.get(k) for k in ('command', 'git_commit', 'device', 'software')}
  if not steps or not wall_ms:
    sys.exit('give --bench, or --steps and --wall_ms')
  with gzip.open(a.hlo, 'rt') as f:
    ops = profile.hlo_ops(f.read())
  summary = profile.profile_summary(profile.trace_op_seconds(a.trace, ops), ops, steps,
                                    steps * wall_ms * 1e-3)
  print('\n'.join(profile.describe(summary)))
  if a.json:
    cli.write_json(a.json, dict(cli.provenance(), profiled_by=profiled_by, stage=a.stage, profile=summary))


if __name__ == '__main__':
  main()
