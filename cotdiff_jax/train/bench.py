"""One stage's update timed on synthetic batches, with its model FLOPs (experiments.bench_train is the
command; docs/benchmarks.md holds what it measured)."""
from __future__ import annotations

import os
import time


def _flops(compiled) -> float:
  """XLA's FLOP count of a compiled computation (0 where the backend gives none)."""
  ca = compiled.cost_analysis()
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else {}
  return float((ca or {}).get('flops', 0.0))


def peak_flops(n: int) -> float:
  import jax
  import jax.numpy as jnp
  a = jnp.ones((n, n), jnp.bfloat16)
  f = jax.jit(lambda x: x @ x)
  f(a).block_until_ready()
  reps = 5
  t = time.perf_counter()
  for _ in range(reps):
    out = f(a)
  out.block_until_ready()
  return 2.0 * n ** 3 * reps / (time.perf_counter() - t)


def bench_stage(c, stage: str, steps: int, profile_dir: str | None = None,
                frozen_grads: str = 'skip', count_only: bool = False) -> dict:
  import jax
  import jax.numpy as jnp
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.train import flops as flops_lib
  from cotdiff_jax.train import optim, sharding, source, stages, state as state_lib
  from experiments.configs import train as T
  mcfg = T.resolve(c)
  mesh = sharding.make_mesh()
  gb = sharding.global_batch_size(c.per_device_batch, mesh)
  compute = jnp.bfloat16 if mcfg.dtype == 'bfloat16' else jnp.float32

  # The reference models take the same parameters (ABSENT_MEANS: the fused paths are parameter-
  # compatible) and initialise on any backend, where cuDNN's attention needs a GPU even to initialise.
  reference = models_lib.make_models(models_lib.with_reference_kernels(mcfg))
  params = stages.init_params(reference, jax.random.key(0), stage, c.policy.head)
  trainable = stages.trainable_mask(stage, params, c.diffusion.freeze_align)
  tx = optim.make_optimizer(c.optim, trainable)
  st = sharding.replicate(state_lib.make_train_state(params, tx, 0), mesh)

  def update_of(models):
    return state_lib.make_update_fn(stages.make_loss(stage, models, c), tx, 0.99, compute, mesh=mesh,
                                    trainable=trainable if frozen_grads == 'skip' else None)

  batch = sharding.shard_batch(source.SyntheticSource(c.env, 8, 0, 0, gb).batch(0), mesh)
  model_flops = flops_lib.model_flops(update_of(reference), st, batch)
  if count_only:
    return dict(stage=stage, global_batch=gb, flops_per_step=model_flops, dtype=mcfg.dtype,
                frozen_grads=frozen_grads)
  update = update_of(models_lib.make_models(mcfg))
  t = time.perf_counter()
  compiled = update.lower(st, batch).compile()
  compile_s = time.perf_counter() - t
  flops_compiled = _flops(compiled)
  st, m = compiled(st, batch)
  jax.block_until_ready(m)
  t = time.perf_counter()
  for _ in range(steps):
    st, m = compiled(st, batch)
  jax.block_until_ready(m)
  step_s = (time.perf_counter() - t) / steps
  row = dict(stage=stage, global_batch=gb, step_s=step_s, examples_per_s=gb / step_s,
             flops_per_step=model_flops, flops_compiled=flops_compiled, compile_s=compile_s,
             dtype=mcfg.dtype, frozen_grads=frozen_grads, stem_impl=mcfg.vision.get('stem_impl', 'conv'),
             attn_impl=mcfg.unet.get('attn_impl', 'xla'))
  if profile_dir:
    from cotdiff_jax.train import profile
    _, row['profile'] = profile.profile_update(compiled, st, batch, os.path.join(profile_dir, stage))
  return row
