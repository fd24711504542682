"""F's actions in L3-combo rotate episodes with oracle subgoals: does F ever put an object down in place?"""
import json, re, sys, numpy as np
from cotdiff_jax.eval import records
from envs.tabletop.tasks.base import wrap_angle
out = {}
for task in sys.argv[2].split(','):
  name = records.record_name('oracle_subgoal', task, 'L3-combo', 0)
  a, doc = records.load_records(sys.argv[1], name)
  rows = []
  for i, ep in enumerate(doc['episodes']):
    m = re.search(r'then rotate .* by (\S+) degrees', ep['prompt'])
    if not m:
      continue
    n = int(a['steps'][i])
    act = a['actions'][i, :n]
    travel = np.linalg.norm(act[:, 3:5] - act[:, 0:2], axis=1)
    turn = np.rad2deg(np.abs(np.asarray(wrap_angle(act[:, 5] - act[:, 2]))))
    rows.append(dict(angle=m.group(1), success=bool(a['success'][i]), steps=n,
                     last_travel_m=round(float(travel[-1]), 3), last_turn_deg=round(float(turn[-1]), 1),
                     min_travel_m=round(float(travel.min()), 3)))
  out[task] = rows
  ok = [r for r in rows if r['success']]
  print(task, f'{len(rows)} rotate episodes, {len(ok)} solved; actions with travel < 0.05 m in',
        sum(r['min_travel_m'] < 0.05 for r in rows), 'episodes', flush=True)
  for r in rows:
    print('  ', r)
json.dump(out, open(sys.argv[3], 'w'), indent=1)
