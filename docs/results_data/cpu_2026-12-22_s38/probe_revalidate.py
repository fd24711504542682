"""Session 38's failed gpu-preset probe on fresh train-split keyframes (seed 11, episodes it never saw),
decoded per query (the old rule) and with look-alike objects matched as a group (the new rule)."""
import json, sys
import numpy as np
sys.path.insert(0, '.')
from cotdiff_jax.metrics import validate as val, probe as probelib, features as featlib

params, meta = val.load_frozen(sys.argv[1], 'probe', require_passed=False)
dec = probelib.make_decode_fn(probelib.PositionProbe(meta['config']['width']), params, 0)
z = np.load(sys.argv[2])
tasks, ep = list(z['tasks']), int(z['ep'])
q = featlib.MAX_PICKABLE
visible = np.stack([np.any(z['ids'][:, 0] == k + 1, axis=(1, 2)) for k in range(q)], 1)
valid = visible & z['pickable']
ref = z['pos'][..., :2]
old = dec(z['images'], z['shape'], z['texture'])
new = dec(z['images'], z['shape'], z['texture'], ref_pos=ref, valid=valid)
task_of = np.array(tasks)[z['episode'] // ep]
out = {}
for name, rows in [(t, task_of == t) for t in tasks] + [('all', np.ones(len(task_of), bool))]:
  v = valid[rows]
  acc = lambda xy: float(np.mean(np.linalg.norm(xy[rows] - ref[rows], axis=-1)[v] <= 0.05))
  out[name] = dict(objects=int(v.sum()), keyframes=int(rows.sum()), per_query=round(acc(old), 4), lookalikes_matched=round(acc(new), 4))
  print(name, out[name])
json.dump(dict(probe_sha256=meta['sha256'], data='train split, seed stream 11, %d episodes per task' % ep, tol_m=0.05, tasks=out),
          open('logs_s38/probe_revalidate.json', 'w'), indent=1)
