"""Per-stage step counts that fit a training budget, from bench_train's measured step times."""
import json, sys
bench, budget = sys.argv[1], float(sys.argv[2])
rows = {r['stage']: r['step_s'] for r in json.load(open(bench))['stages']}
rows['abstract'] = rows['policy'] * 1.5
share = dict(policy=0.2, align=0.15, diffusion=0.45, abstract=0.2)
out = []
for k, f in share.items():
  per = rows[k] * 1.3 + 0.004
  n = int(min(20000, max(500, f * budget / per)))
  out.append(f'{k}={n // 100 * 100}')
print(','.join(out))
