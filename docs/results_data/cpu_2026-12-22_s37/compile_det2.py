import jax, numpy as np
from concurrent.futures import ThreadPoolExecutor
from envs import rollout
from envs.tabletop import config as envcfg, env as envlib
def mk(t):
  cfg = envcfg.env_config(t, 'L1'); cfg.height, cfg.width = 64, 128
  return rollout.make_rollout_fn(envlib.make_env(t, 'L1', cfg))
t, u = 'same_shape', 'rearrange'
keys = {t: rollout.episode_keys(t, 'L1', 'train', 7, 0, 2), u: rollout.episode_keys(u, 'L1', 'train', 7, 0, 2)}
r = mk(t); ref = jax.tree.map(np.asarray, r(keys[t]))
def check(name, exe, run):
  v = jax.tree.map(np.asarray, exe(run.place(keys[t])))
  bad = [k for k in ref if not np.array_equal(ref[k], v[k])]
  print(name, 'same as a lone compile' if not bad else 'DIFFERS: ' + ','.join(bad), flush=True)
for trial in (1, 2):
  runs = {t: mk(t), u: mk(u)}
  lowered = {n: runs[n].lower(keys[n]) for n in runs}          # tracing one after the other
  with ThreadPoolExecutor(2) as pool:
    fut = {n: pool.submit(lowered[n].compile) for n in runs}
    exe = {n: f.result() for n, f in fut.items()}
  check(f'F{trial} lowered in turn, XLA compiles in parallel', exe[t], runs[t])
  runs = {t: mk(t), u: mk(u)}
  exe = rollout.compile_in_parallel(runs, keys)
  check(f'D{trial} traced and compiled in parallel', exe[t], runs[t])
