"""python -m experiments.bench_train [--config=experiments/configs/train.py:tiny|gpu] [--steps N] [--json FILE]
    [--profile DIR] [--count_only]

Examples/s, step time and model FLOPs utilisation of each stage's update on synthetic batches of the
configured global batch. Peak: a large bf16 matmul timed on the same device in the same run.
MFU = (model FLOPs / step time) / peak.

Model FLOPs: the matrix products and convolutions of the update's jaxpr, forward and backward
(cotdiff_jax/train/flops.py), traced with the reference implementations (`vision.stem_impl=conv`,
`unet.attn_impl=xla`) whatever the config picks, so that one model has one count on every backend and
under every kernel choice. XLA's count of the compiled update is reported beside it (`flops_compiled`)
but not used: on the GPU it leaves cuDNN's convolutions and fused attention out (session 46: 539 GFLOP
a step at the gpu preset against the model's 1,879), while on the CPU the two agree within 6%.

--count_only: the model FLOPs of each stage's update and nothing else (no compile, no timing): how a
time measured elsewhere becomes an MFU.

--profile DIR: after the timed steps, 3 more under jax.profiler (cotdiff_jax/train/profile.py), the
trace in DIR/<stage>/ (perfetto_trace.json.gz opens in ui.perfetto.dev) beside the compiled update's HLO
(update_hlo.txt.gz, which the trace's op names name), and in the JSON where the update's time
goes: each XLA op's time per step from the trace, grouped by what the compiled HLO says the op is
(convolution, matmul, reduction or elementwise fusion, copy, ...), the busy time against the step's wall
time (on a GPU the rest is launch gaps and host work; a CPU runs ops on several threads at once, so
there busy can exceed wall), and the slowest ops.
"""

from absl import flags

from cotdiff_jax.train import bench
from experiments import cli

_CONFIG = cli.define_config('train')
_STEPS = flags.DEFINE_integer('steps', 5, 'timed updates per stage (after one warm-up)')
_STAGES = flags.DEFINE_list('stages', ['align', 'diffusion', 'policy'], 'stages to time')
_MATMUL = flags.DEFINE_integer('matmul', None, 'peak matmul size (default 8192 on GPU, 1024 on CPU)')
_JSON = flags.DEFINE_string('json', None, 'write the results here')
_PROFILE = flags.DEFINE_string('profile', None, 'trace a few more updates per stage into DIR/<stage>/')
_COUNT_ONLY = flags.DEFINE_bool('count_only', False, "model FLOPs per stage only: traced, not compiled or "
                                 "timed (cheap on a CPU; the count is the same on every backend)")
_FROZEN = flags.DEFINE_enum('frozen_grads', 'skip', ['skip', 'compute'],
                            "frozen parts' backward pass: 'skip' (stop_gradient, what training does) or "
                            "'compute' (the update before session 44, for a side-by-side ratio)")


def main(argv):
  del argv
  c = _CONFIG.value
  c.data.source = 'synthetic'
  from experiments.configs import train as T
  T.validate(c)
  if _COUNT_ONLY.value:
    rows = [bench.bench_stage(c, s, 0, frozen_grads=_FROZEN.value, count_only=True) for s in _STAGES.value]
    for r in rows:
      print(f'{r["stage"]:10s} batch {r["global_batch"]:5d}  model {r["flops_per_step"] / 1e9:10.2f} GFLOP a step  '
            f'{r["flops_per_step"] / r["global_batch"] / 1e9:8.3f} an example', flush=True)
    if _JSON.value:
      cli.write_json(_JSON.value, dict(cli.provenance(), preset=c.preset, stages=rows))
    return
  import jax
  n = _MATMUL.value or (8192 if jax.default_backend() == 'gpu' else 1024)
  peak = bench.peak_flops(n)
  print(f'peak (bf16 {n}^3 matmul): {peak / 1e12:.2f} TFLOP/s', flush=True)
  rows = []
  out = dict(cli.provenance(), preset=c.preset, peak_flops=peak, peak_matmul=n, stages=rows)
  for stage in _STAGES.value:
    r = bench.bench_stage(c, stage, _STEPS.value, _PROFILE.value, _FROZEN.value)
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
