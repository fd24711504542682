"""One env step at batch A and batch B on this backend: are the first 16 episodes' states bit-identical?

  A=19 B=16 python docs/results_data/cpu_2026-12-23_s39/batch_physics.py

sweep_without_touching at the gpu preset, eval seed 0, one random action per episode (rng seed 0)."""
import os, jax, jax.numpy as jnp, numpy as np
from envs.tabletop import env as envlib
from experiments.configs import eval as ec
A, B = int(os.environ['A']), int(os.environ['B'])
c = ec.get_config('gpu')
env = ec.make_eval_env(c, 'sweep_without_touching', 'L1')
keys = jnp.stack([envlib.episode_key('sweep_without_touching', 'L1', 'eval', 0, i) for i in range(max(A, B))])
reset = jax.jit(jax.vmap(env.reset)); step = jax.jit(jax.vmap(env.step))
a = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (max(A, B), 6)).astype(np.float32))
qa = np.asarray(step(reset(keys[:A]), a[:A]).data.qpos)[:16]
qb = np.asarray(step(reset(keys[:B]), a[:B]).data.qpos)[:16]
print(f'batch {A} vs {B}: qpos max diff {float(np.abs(qa - qb).max()):.3g}')
