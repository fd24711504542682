"""python -m experiments.bench_train [--config=experiments/configs/train.py:tiny|gpu] [--steps N] [--json FILE]
    [--profile DIR]

Examples/s, step time and model FLOPs utilisation of each stage's update on synthetic batches of the
configured global batch. Peak: a large bf16 matmul timed on the same device in the same run.
MFU = (model FLOPs / step time) / peak.

Model FLOPs: XLA's cost analysis of the update as lowered (before backend optimisation), with the
reference implementations (`vision.stem_impl=conv`, `unet.attn_impl=xla`) whatever the config picks, so
that one model has one count on every backend and under every kernel choice. The compiled update's own
count is reported beside it (`flops_compiled`) but is not used: on the GPU it leaves out the work of
library calls (cuDNN convolutions and fused attention), 3.6x fewer FLOPs than the model does at the gpu
preset and 7.8x fewer with E 8x wider (docs/benchmarks.md, session 46), while on the CPU the two agree
within 5%.

--profile DIR: after the timed steps, 3 more under jax.profiler (cotdiff_jax/train/profile.py), the
trace in DIR/<stage>/ (perfetto_trace.json.gz opens in ui.perfetto.dev) beside the compiled update's HLO
(update_hlo.txt.gz, which the trace's op names name), and in the JSON where the update's time
goes: each XLA op's time per step from the trace, grouped by what the compiled HLO says the op is
(convolution, matmul, reduction or elementwise fusion, copy, ...), the busy time against the step's wall
time (on a GPU the rest is launch gaps and host work; a CPU runs ops on several threads at once, so
there busy can exceed wall), and the slowest ops.
"""
import os
import time

from absl import flags

from experiments import cli

_CONFIG = cli.define_config('train')
_STEPS = flags.DEFINE_integer('steps', 5, 'timed updates per stage (after one warm-up)')
_STAGES = flags.DEFINE_list('stages', ['align', 'diffusion', 'policy'], 'stages to time')
_MATMUL = flags.DEFINE_integer('matmul', None, 'peak matmul size (default 8192 on GPU, 1024 on CPU)')
_JSON = flags.DEFINE_string('json', None, 'write the results here')
_PROFILE = flags.DEFINE_string('profile', None, 'trace a few more updates per stage into DIR/<stage>/')
_FROZEN = flags.DEFINE_enum('frozen_grads', 'skip', ['skip', 'compute'],
                            "frozen parts' backward pass: 'skip' (stop_gradient, what training does) or "
                            "'compute' (the update before session 44, for a side-by-side ratio)")


def _flops(stage_or_lowered) -> float:
  """XLA's FLOP count of a Lowered or Compiled computation (0 where the backend gives none)."""
  ca = stage_or_lowered.cost_analysis()
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else {}
  return float((ca or {}).get('flops', 0.0))


REFERENCE_IMPLS = {'vision': ('stem_impl', 'conv'), 'unet': ('attn_impl', 'xla')}


def reference_model_config(mcfg):
  """The same model with the reference implementation of every part that has a fused one: the
  parameters and the maths are the same, and XLA can count all of its work."""
  ref = mcfg.copy_and_resolve_references()
  for part, (key, value) in REFERENCE_IMPLS.items():
    ref[part][key] = value
  return ref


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
                frozen_grads: str = 'skip') -> dict:
  import jax
  import jax.numpy as jnp
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.train import optim, sharding, source, stages, state as state_lib
  from experiments.configs import train as T
  mcfg = T.resolve(c)
  mesh = sharding.make_mesh()
  gb = sharding.global_batch_size(c.per_device_batch, mesh)
  compute = jnp.bfloat16 if mcfg.dtype == 'bfloat16' else jnp.float32

  def update_of(model_cfg):
    models = models_lib.make_models(model_cfg)
    params = stages.init_params(models, jax.random.key(0), stage, c.policy.head)
    trainable = stages.trainable_mask(stage, params, c.diffusion.freeze_align)
    tx = optim.make_optimizer(c.optim, trainable)
    st = sharding.replicate(state_lib.make_train_state(params, tx, 0), mesh)
    return st, state_lib.make_update_fn(stages.make_loss(stage, models, c), tx, 0.99, compute, mesh=mesh,
                                        trainable=trainable if frozen_grads == 'skip' else None)

  st, update = update_of(mcfg)
  batch = sharding.shard_batch(source.SyntheticSource(c.env, 8, 0, 0, gb).batch(0), mesh)
  ref_st, ref_update = update_of(reference_model_config(mcfg))
  model_flops = _flops(ref_update.lower(ref_st, batch))
  del ref_st, ref_update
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


def main(argv):
  del argv
  c = _CONFIG.value
  c.data.source = 'synthetic'
  from experiments.configs import train as T
  T.validate(c)
  import jax
  n = _MATMUL.value or (8192 if jax.default_backend() == 'gpu' else 1024)
  peak = peak_flops(n)
  print(f'peak (bf16 {n}^3 matmul): {peak / 1e12:.2f} TFLOP/s', flush=True)
  rows = []
  out = dict(cli.provenance(), preset=c.preset, peak_flops=peak, peak_matmul=n, stages=rows)
  for stage in _STAGES.value:
    r = bench_stage(c, stage, _STEPS.value, _PROFILE.value, _FROZEN.value)
    r['mfu'] = r['flops_per_step'] / r['step_s'] / peak if peak > 0 else 0.0
    rows.append(r)
    print(f'{stage:10s} batch {r["global_batch"]:5d}  {r["examples_per_s"]:9.1f} ex/s  step '
          f'{1e3 * r["step_s"]:8.2f} ms  {r["flops_per_step"] / 1e9:8.2f} GFLOP  MFU {100 * r["mfu"]:5.1f}%  '
          f'(compiled count {r["flops_compiled"] / 1e9:.2f} GFLOP; compile {r["compile_s"]:.1f} s)', flush=True)
    if 'profile' in r:
      from cotdiff_jax.train import profile
      print('\n'.join('  ' + line for line in profile.describe(r['profile'])), flush=True)
    if _JSON.value:  # after every stage, so a run cut short still leaves what it measured
      cli.write_json(_JSON.value, out)
  print(f'on {out["device"]}')


if __name__ == '__main__':
  cli.run(main)
