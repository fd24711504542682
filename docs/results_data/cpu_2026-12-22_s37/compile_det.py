import time, jax, numpy as np, sys
from concurrent.futures import ThreadPoolExecutor
from envs import rollout
from envs.tabletop import config as envcfg, env as envlib
def mk(t):
  cfg = envcfg.env_config(t, 'L1'); cfg.height, cfg.width = 64, 128
  return rollout.make_rollout_fn(envlib.make_env(t, 'L1', cfg))
t = 'same_shape'
keys = rollout.episode_keys(t, 'L1', 'train', 7, 0, 2)
res = {}
r = mk(t); res['A jit call'] = jax.tree.map(np.asarray, r(keys))
r = mk(t); exe = r.compile(keys); res['B aot, main thread'] = jax.tree.map(np.asarray, exe(r.place(keys)))
r = mk(t); exe = ThreadPoolExecutor(1).submit(r.compile, keys).result(); res['C aot, one worker thread'] = jax.tree.map(np.asarray, exe(r.place(keys)))
r = mk(t); r2 = mk('rearrange'); k2 = rollout.episode_keys('rearrange', 'L1', 'train', 7, 0, 2)
ex = rollout.compile_in_parallel({t: r, 'rearrange': r2}, {t: keys, 'rearrange': k2}); res['D parallel with rearrange'] = jax.tree.map(np.asarray, ex[t](r.place(keys)))
r = mk(t); res['E jit call again'] = jax.tree.map(np.asarray, r(keys))
ref = res['A jit call']
for name, v in res.items():
  same = all(np.array_equal(ref[k], v[k]) for k in ref)
  print(name, 'same as A' if same else 'DIFFERS from A: ' + ','.join(k for k in ref if not np.array_equal(ref[k], v[k])), flush=True)
