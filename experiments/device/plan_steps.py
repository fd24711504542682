"""Per-stage step counts that fit a training budget, from bench_train's measured step times."""
import json, sys
bench, budget = sys.argv[1], float(sys.argv[2])
# Seconds per step of train_all at the gpu preset (batch 64) on 1 x H100, data refresh included (session 4
# of 2026-12-13, docs/benchmarks.md): the fallback for stages bench_train did not reach.
MEASURED_H100 = dict(policy=1 / 120, align=1 / 48, diffusion=1 / 29, abstract=1 / 74)
try:
  rows = {r['stage']: r['step_s'] for r in json.load(open(bench))['stages']}
except (OSError, ValueError, KeyError):
  rows = {}
rows = {k: rows.get(k, v) for k, v in MEASURED_H100.items()}
share = dict(policy=0.2, align=0.15, diffusion=0.45, abstract=0.2)
out = []
for k, f in share.items():
  per = rows[k] * 1.3 + 0.004
  n = int(min(20000, max(500, f * budget / per)))
  out.append(f'{k}={n // 100 * 100}')
print(','.join(out))
