"""Benchmark the env: physics steps/s, primitives/s and oracle episodes/s with keyframes, per task family
and batch size, on the current backend; beside them, in the same run, C MuJoCo (mujoco.rollout over the
same scene and step count, all cores) as the reference ratio.

  python -m experiments.bench_env [--batch_sizes 16] [--families rearrange,reasoning,constraints] [--json FILE]

Times are wall-clock after block_until_ready, the first call (compile) timed and reported separately.
Episodes/s counts complete oracle episodes: reset (scene, prompt images, object crops), every
primitive's physics steps, every keyframe in every view. Figures go to docs/benchmarks.md.
"""
from __future__ import annotations

import os
import time

from absl import flags

from experiments import cli

_BATCH = flags.DEFINE_string('batch_sizes', None, 'comma-separated batch sizes (default: 16 on CPU, '
                             '256,1024,4096 on GPU)')
_FAMILIES = flags.DEFINE_string('families', 'rearrange,reasoning,constraints', 'task families')
_REPEATS = flags.DEFINE_integer('repeats', 3, 'timed calls per measurement')
_JSON = flags.DEFINE_string('json', None, 'write the figures to this JSON file')
_NO_C = flags.DEFINE_bool('skip_c_mujoco', False, 'skip the C MuJoCo reference')

FAMILY_TASK = {'rearrange': 'rearrange', 'reasoning': 'same_texture', 'constraints': 'sweep_without_exceeding'}


def _timed(fn, repeats):
  import jax
  t0 = time.perf_counter()
  jax.block_until_ready(fn(0))
  compile_s = time.perf_counter() - t0
  times = []
  for r in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(r + 1))
    times.append(time.perf_counter() - t0)
  return compile_s, min(times)


def bench_rollout(family: str, batch: int, repeats: int) -> dict:
  from envs import rollout
  from envs.tabletop import env as envlib
  task = FAMILY_TASK[family]
  env = envlib.make_env(task, 'L1')
  run = rollout.make_rollout_fn(env)
  keys = lambda r: rollout.episode_keys(task, 'L1', 'eval', 999, r * batch, batch)
  compile_s, t = _timed(lambda r: run(keys(r)), repeats)
  n = env.max_oracle_steps
  steps_per_prim = env.cfg.physics.push_steps if env.task.primitive == 'push' else env.cfg.physics.pick_place_steps
  return {
      'family': family, 'task': task, 'batch': batch, 'compile_s': compile_s, 'batch_time_s': t,
      'episodes_per_s': batch / t, 'primitives_per_s': batch * n / t,
      'physics_steps_per_s': batch * n * steps_per_prim / t,
      'primitives_per_episode': n, 'physics_steps_per_primitive': steps_per_prim,
  }


def bench_physics_only(family: str, batch: int, repeats: int) -> dict:
  """One primitive on a batch of reset scenes, no rendering: the physics share of the cost."""
  import jax

  from envs import rollout
  from envs.tabletop import env as envlib, primitives
  task = FAMILY_TASK[family]
  env = envlib.make_env(task, 'L1')
  keys = rollout.episode_keys(task, 'L1', 'eval', 998, 0, batch)
  states = jax.jit(jax.vmap(env.reset))(keys)
  run = primitives.push if env.task.primitive == 'push' else primitives.pick_place
  kp = env.num_pickable

  def one(state):
    obj = env.obj_state(state)
    action = env.task.oracle(state.spec, obj, state.progress)
    mon = lambda pos, quat: env.task.monitor(state.spec, pos, quat)
    data, info = run(env.fm, state.data, action, state.spec.active[:kp], mon, env.cfg)
    return data.qpos

  f = jax.jit(jax.vmap(one))
  compile_s, t = _timed(lambda r: f(states), repeats)
  steps = env.cfg.physics.push_steps if env.task.primitive == 'push' else env.cfg.physics.pick_place_steps
  return {'family': family, 'batch': batch, 'compile_s': compile_s, 'primitive_time_s': t,
          'physics_steps_per_s': batch * steps / t, 'primitives_per_s': batch / t}


def bench_c_mujoco(family: str, batch: int, nstep: int) -> dict:
  """C MuJoCo on the same MJCF, same batch and step count, one MjData per core (mujoco.rollout)."""
  import mujoco
  import numpy as np
  from mujoco import rollout as mj_rollout

  from envs.tabletop import env as envlib
  env = envlib.make_env(FAMILY_TASK[family], 'L1')
  m = env.fm.mj_model
  nthread = os.cpu_count() or 1
  datas = [mujoco.MjData(m) for _ in range(nthread)]
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state = np.zeros((mujoco.mj_stateSize(m, spec),))
  mujoco.mj_getState(m, d, state, spec)
  init = np.tile(state, (batch, 1))
  mj_rollout.rollout(m, datas, init, nstep=10)  # warm the thread pool
  t0 = time.perf_counter()
  mj_rollout.rollout(m, datas, init, nstep=nstep)
  t = time.perf_counter() - t0
  return {'family': family, 'batch': batch, 'nstep': nstep, 'threads': nthread, 'time_s': t,
          'physics_steps_per_s': batch * nstep / t}


def main(argv):
  del argv
  import jax
  backend = jax.default_backend()
  batches = [int(b) for b in (_BATCH.value or ('16' if backend == 'cpu' else '256,1024,4096')).split(',')]
  rows = {**cli.provenance(), 'date': time.strftime('%Y-%m-%d'), 'cpu_count': os.cpu_count(), 'results': []}
  print(f'device: {rows["device"]}, commit {rows["git_commit"]}')
  for family in _FAMILIES.value.split(','):
    for b in batches:
      r = bench_rollout(family, b, _REPEATS.value)
      p = bench_physics_only(family, b, _REPEATS.value)
      r['physics_only'] = p
      if not _NO_C.value:
        c = bench_c_mujoco(family, b, r['physics_steps_per_primitive'] * r['primitives_per_episode'])
        r['c_mujoco'] = c
        r['mjx_vs_c_physics_ratio'] = p['physics_steps_per_s'] / c['physics_steps_per_s']
      rows['results'].append(r)
      print(f'{family:12s} B={b:5d}  {r["episodes_per_s"]:9.2f} episodes/s  {r["primitives_per_s"]:9.1f} '
            f'primitives/s  physics(in rollout) {r["physics_steps_per_s"]:11.0f} steps/s  '
            f'physics only {p["physics_steps_per_s"]:11.0f} steps/s  compile {r["compile_s"]:.1f}s'
            + (f'  C MuJoCo {r["c_mujoco"]["physics_steps_per_s"]:11.0f} steps/s '
               f'({r["c_mujoco"]["threads"]} threads)' if 'c_mujoco' in r else ''), flush=True)
  if _JSON.value:
    cli.write_json(_JSON.value, rows)
    print(f'wrote {_JSON.value}')


if __name__ == '__main__':
  cli.run(main)
