import time, jax, numpy as np
from envs import rollout
from envs.tabletop import config as envcfg, env as envlib
tasks = ('rearrange', 'same_shape')
def runs_for():
  out = {}
  for t in tasks:
    cfg = envcfg.env_config(t, 'L1'); cfg.height, cfg.width = 64, 128
    out[t] = rollout.make_rollout_fn(envlib.make_env(t, 'L1', cfg))
  return out
keys = {t: rollout.episode_keys(t, 'L1', 'train', 7, 0, 2) for t in tasks}
r = runs_for(); t0 = time.time(); seq = {}
for t in tasks:
  a = time.time(); seq[t] = jax.tree.map(np.asarray, r[t](keys[t])); print('sequential', t, f'{time.time()-a:.1f}s (compile+run)')
a = time.time(); [r[t](keys[t]) for t in tasks]; jax.block_until_ready(r[tasks[-1]](keys[tasks[-1]])); print(f'run only, both: {time.time()-a:.1f}s')
print(f'sequential total {time.time()-t0:.1f}s')
r2 = runs_for(); t0 = time.time(); exe = rollout.compile_in_parallel(r2, keys); print(f'parallel compile {time.time()-t0:.1f}s')
par = {t: jax.tree.map(np.asarray, exe[t](r2[t].place(keys[t]))) for t in tasks}
print('identical:', all(np.array_equal(seq[t][k], par[t][k]) for t in tasks for k in seq[t]))
for t in tasks:
  for k in seq[t]:
    a, b = seq[t][k], par[t][k]
    if not np.array_equal(a, b, equal_nan=a.dtype.kind == 'f'):
      print('DIFF', t, k, a.dtype, a.shape, np.abs(a.astype(float) - b.astype(float)).max())
print('identical with NaN equal:', all(np.array_equal(seq[t][k], par[t][k], equal_nan=seq[t][k].dtype.kind == 'f') for t in tasks for k in seq[t]))
