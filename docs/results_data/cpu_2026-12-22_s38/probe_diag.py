"""Where does session 38's failed gpu-preset probe go wrong? Decode fresh train-split keyframes (seed 11,
not the probe's stream 7) per task and sort each miss: confused with another object (decoded within tol
of another visible pickable), partly hidden (few pixels), or elsewhere."""
import json, sys, time
import numpy as np
sys.path.insert(0, '.')
from experiments import train_metric_nets as tmn
from cotdiff_jax.metrics import validate as val, probe as probelib, features as featlib

D = sys.argv[1]; EP = int(sys.argv[2]) if len(sys.argv) > 2 else 16
params, meta = val.load_frozen(D, 'probe', require_passed=False)
net = probelib.PositionProbe(meta['config']['width'])
dec = probelib.make_decode_fn(net, params, 0)
tasks = tuple(sys.argv[3].split(',')) if len(sys.argv) > 3 else tmn.PRESETS['gpu']['tasks']
t0 = time.time()
table, pairs, env_cfg = tmn.generate_table(tasks, EP, EP, 11)
print('rollouts', round(time.time() - t0), 's; env hash', tmn._env_hash(env_cfg), 'probe env', meta.get('env_config_hash'))
q = featlib.MAX_PICKABLE
np.savez('/tmp/probe_diag_table.npz', tasks=np.array(tasks), ep=EP, **{k: table[k] for k in ('images', 'ids', 'shape', 'texture', 'pos', 'pickable', 'episode')})
xy = dec(table['images'], table['shape'], table['texture'])
pix = np.stack([(table['ids'][:, 0] == k + 1).sum(axis=(1, 2)) for k in range(q)], 1)
valid = (pix > 0) & table['pickable']
true = table['pos'][..., :2]
err = np.linalg.norm(xy - true, axis=-1)
# which task each row came from: episode ids are offset per task in generate_table
out = {}
ep_task = np.repeat(np.arange(len(tasks)), EP)
for ti, task in enumerate(tasks):
  rows = ep_task[table['episode']] == ti if table['episode'].max() < len(ep_task) else None
  if rows is None:
    print('episode ids not per-task contiguous'); break
  v = valid[rows]; e = err[rows]; xyr = xy[rows]; tr = true[rows]; px = pix[rows]
  sh = table['shape'][rows][:, :q]; tx = table['texture'][rows][:, :q]
  miss = v & (e > 0.05)
  confused = hidden = same_look = 0
  for i, k in zip(*np.nonzero(miss)):
    others = [j for j in range(q) if j != k and v[i, j]]
    d = [np.linalg.norm(xyr[i, k] - tr[i, j]) for j in others]
    if d and min(d) <= 0.05:
      confused += 1
      j = others[int(np.argmin(d))]
      same_look += int(sh[i, j] == sh[i, k] or tx[i, j] == tx[i, k])
    if px[i, k] < 20:
      hidden += 1
  out[task] = dict(objects=int(v.sum()), accuracy=round(float(1 - miss.sum() / max(v.sum(), 1)), 3),
                   misses=int(miss.sum()), confused_with_other=confused, of_which_share_shape_or_texture=same_look,
                   under_20_pixels=hidden, median_err_miss=round(float(np.median(e[miss])), 3) if miss.any() else None,
                   median_pixels_hit=float(np.median(px[v & ~miss])), median_pixels_miss=float(np.median(px[miss])) if miss.any() else None)
  print(task, out[task], flush=True)
allv = valid; allmiss = valid & (err > 0.05)
print('overall accuracy', round(float(1 - allmiss.sum() / allv.sum()), 4), 'objects', int(allv.sum()))
json.dump(out, open('logs_s38/probe_diag.json', 'w'), indent=1)
