"""python -m experiments.bench_train [--config=experiments/configs/train.py:tiny|gpu] [--steps N] [--json FILE]
    [--profile DIR]

Examples/s, step time and model FLOPs utilisation of each stage's update on synthetic batches of the
configured global batch. FLOPs: the compiled update's own count (XLA cost_analysis); peak: a large
bf16 matmul timed on the same device in the same run. MFU = (FLOPs / step time) / peak.

--profile DIR: after the timed steps, PROFILE_STEPS more under jax.profiler, the trace in
DIR/<stage>/ (perfetto_trace.json.gz opens in ui.perfetto.dev) beside the compiled update's HLO
(update_hlo.txt.gz, which the trace's op names name), and in the JSON where the update's time
goes: each XLA op's time per step from the trace, grouped by what the compiled HLO says the op is
(convolution, matmul, reduction or elementwise fusion, copy, ...), the busy time against the step's wall
time (on a GPU the rest is launch gaps and host work; a CPU runs ops on several threads at once, so
there busy can exceed wall), and the slowest ops.
"""
import glob
import gzip
import json
import os
import re
import time

from absl import flags

from experiments import cli

_CONFIG = cli.define_config('train')
_STEPS = flags.DEFINE_integer('steps', 5, 'timed updates per stage (after one warm-up)')
_STAGES = flags.DEFINE_list('stages', ['align', 'diffusion', 'policy'], 'stages to time')
_MATMUL = flags.DEFINE_integer('matmul', None, 'peak matmul size (default 8192 on GPU, 1024 on CPU)')
_JSON = flags.DEFINE_string('json', None, 'write the results here')
_PROFILE = flags.DEFINE_string('profile', None, 'trace PROFILE_STEPS more updates per stage into DIR/<stage>/')

PROFILE_STEPS = 3
TOP = 15

_HLO_LINE = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+) = .*?\s([a-z][\w\-]*)\(')
_COMPUTATION = re.compile(r'^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s[^=]*\{\s*$')
_WRAPPERS = re.compile(r'\b(?:transpose|jvp|vmap|remat|checkpoint|pjit)\(')


def hlo_ops(hlo_text: str) -> dict:
  """{instruction name: (kind, scope)} of a compiled module's HLO text.

  kind, what a profile is grouped by: 'convolution', 'matmul', 'reduction fusion', 'elementwise
  fusion', 'copy / transpose', or the opcode. A fusion is named by what it holds: its fused
  computation's convolution or dot, else its XLA kind (kInput fusions are reductions); custom calls by
  their target (cuDNN convolutions, cuBLAS gemms). scope: the model path its metadata names, three
  levels deep without the jit / jvp / transpose wrappers ('denoise/unet/mid_attn'), or 'other'
  (the optimizer, the loss's arithmetic)."""
  lines, body, comp = {}, {}, None
  for line in hlo_text.splitlines():
    m = _HLO_LINE.match(line)
    if not m:
      head = _COMPUTATION.match(line)
      if head:
        comp = head.group(1)
        body[comp] = []
      continue
    name, op = m.groups()
    if comp is not None:
      body[comp].append(op)
    lines[name] = (op, line)
  return {name: (_kind_of(op, line, body), _scope_of(line)) for name, (op, line) in lines.items()}


def _kind_of(op: str, line: str, body: dict) -> str:
  low = line.lower()
  if op == 'custom-call':
    if 'conv' in low:
      return 'convolution'
    if 'gemm' in low or 'matmul' in low or 'cublas' in low:
      return 'matmul'
    return 'custom-call'
  if op == 'fusion':
    called = re.search(r'calls=%?([\w.\-]+)', line)
    ops = body.get(called.group(1), []) if called else []
    if 'convolution' in ops:
      return 'convolution'
    if 'dot' in ops or 'triton_gemm' in low:
      return 'matmul'
    if 'kind=kinput' in low or 'reduce' in ops:
      return 'reduction fusion'
    if ops and set(ops) <= {'parameter', 'copy', 'transpose', 'bitcast', 'reshape'}:
      return 'copy / transpose'
    return 'elementwise fusion'
  if op == 'convolution':
    return 'convolution'
  if op == 'dot':
    return 'matmul'
  if op in ('copy', 'transpose', 'copy-start', 'copy-done'):
    return 'copy / transpose'
  if op in ('reduce', 'reduce-window'):
    return 'reduction fusion'
  return op


def _scope_of(line: str) -> str:
  m = re.search(r'op_name="([^"]*)"', line)
  if not m:
    return 'other'
  path = _WRAPPERS.sub('', m.group(1)).replace(')', '')
  parts = [q for q in path.split('/') if q and not q.startswith('jit(')]
  models = [i for i, q in enumerate(parts) if '.' in q and q[0].isupper()]   # 'Planner.denoise'
  if not models:
    return 'other'
  i = models[0]
  return '/'.join([parts[i].split('.', 1)[1]] + parts[i + 1:i + 3])


def _kernel_kind(name: str) -> str:
  """The kind of a device kernel no HLO instruction is named after (a library kernel inside a command
  buffer): cuBLAS / CUTLASS gemms, cuDNN convolutions, copies."""
  low = name.lower()
  if any(t in low for t in ('gemm', 'nvjet', 'cutlass', 'cublas')):
    return 'matmul'
  if any(t in low for t in ('conv', 'xmma', 'cudnn', 'wgrad', 'dgrad')):
    return 'convolution'
  if 'memcpy' in low or 'memset' in low:
    return 'copy / transpose'
  return 'kernel'


def trace_op_seconds(trace_path: str, hlo_names) -> dict:
  """{name: seconds} summed over a perfetto trace's XLA op events (args carry hlo_op); on a GPU its
  device kernels only, so host-side launches are not counted twice. Inside a command buffer (a CUDA
  graph: hlo_op 'command_buffer_N') a kernel carries its fusion's name with '_' for '.', which is
  mapped back to the HLO instruction; a library kernel keeps its own name as 'kernel:NAME'."""
  with gzip.open(trace_path, 'rt') as f:
    events = json.load(f)['traceEvents']
  devices = {e['pid'] for e in events if e.get('ph') == 'M' and e.get('name') == 'process_name'
             and str((e.get('args') or {}).get('name', '')).startswith('/device:')}
  ops = [e for e in events if e.get('ph') == 'X' and (e.get('args') or {}).get('hlo_op')]
  on_device = [e for e in ops if e.get('pid') in devices]
  known = set(hlo_names)
  underscored = {n.replace('.', '_'): n for n in known}
  out = {}
  for e in on_device or ops:
    op = e['args']['hlo_op']
    if op not in known:
      op = underscored.get(e['name'], 'kernel:' + e['name'])
    out[op] = out.get(op, 0.0) + float(e.get('dur', 0.0)) * 1e-6      # perfetto durations are in us
  return out


def profile_summary(op_seconds: dict, ops: dict, steps: int, wall_s: float) -> dict:
  """Per step: busy and wall seconds, seconds and share by op kind and by model scope, and the TOP
  slowest ops (ops: hlo_ops)."""
  busy = sum(op_seconds.values())

  def where(op):
    if op.startswith('kernel:'):
      return _kernel_kind(op[len('kernel:'):]), 'library kernel'
    return ops.get(op, ('unknown', 'other'))

  def table(index):
    acc = {}
    for op, sec in op_seconds.items():
      key = where(op)[index]
      acc[key] = acc.get(key, 0.0) + sec
    top = sorted(acc.items(), key=lambda kv: -kv[1])
    return {k: dict(s_per_step=v / steps, share=v / busy if busy else 0.0) for k, v in top[:TOP]}

  top = sorted(op_seconds.items(), key=lambda kv: -kv[1])[:TOP]
  return dict(
      steps=steps, wall_s_per_step=wall_s / steps, busy_s_per_step=busy / steps,
      busy_fraction=busy / wall_s if wall_s > 0 else 0.0, ops_timed=len(op_seconds),
      by_kind=table(0), by_scope=table(1),
      top_ops=[dict(op=op, kind=where(op)[0], scope=where(op)[1], s_per_step=sec / steps,
                    share=sec / busy if busy else 0.0) for op, sec in top])


def profile_update(compiled, st, batch, out_dir: str):
  """PROFILE_STEPS updates under jax.profiler -> (st, profile_summary of them)."""
  import jax
  os.makedirs(out_dir, exist_ok=True)
  jax.profiler.start_trace(out_dir, create_perfetto_trace=True)
  t = time.perf_counter()
  for _ in range(PROFILE_STEPS):
    st, m = compiled(st, batch)
  jax.block_until_ready(m)
  wall = time.perf_counter() - t
  jax.profiler.stop_trace()
  traces = sorted(glob.glob(os.path.join(out_dir, 'plugins', 'profile', '*', 'perfetto_trace.json.gz')))
  if not traces:
    raise RuntimeError(f'jax.profiler wrote no perfetto trace under {out_dir}')
  hlo = compiled.as_text()
  with gzip.open(os.path.join(out_dir, 'update_hlo.txt.gz'), 'wt') as f:   # what the trace's op names name
    f.write(hlo)
  ops = hlo_ops(hlo)
  summary = profile_summary(trace_op_seconds(traces[-1], ops), ops, PROFILE_STEPS, wall)
  summary['trace'] = traces[-1]
  return st, summary


def _flops(compiled) -> float:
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


def bench_stage(c, stage: str, steps: int, profile_dir: str | None = None) -> dict:
  import jax
  import jax.numpy as jnp
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.train import optim, sharding, source, stages, state as state_lib
  from experiments.configs import train as T
  mcfg = T.resolve(c)
  models = models_lib.make_models(mcfg)
  mesh = sharding.make_mesh()
  gb = sharding.global_batch_size(c.per_device_batch, mesh)
  params = stages.init_params(models, jax.random.key(0), stage, c.policy.head)
  tx = optim.make_optimizer(c.optim, stages.trainable_mask(stage, params, c.diffusion.freeze_align))
  st = sharding.replicate(state_lib.make_train_state(params, tx, 0), mesh)
  compute = jnp.bfloat16 if mcfg.dtype == 'bfloat16' else jnp.float32
  update = state_lib.make_update_fn(stages.make_loss(stage, models, c), tx, 0.99, compute, mesh=mesh)
  batch = sharding.shard_batch(source.SyntheticSource(c.env, 8, 0, 0, gb).batch(0), mesh)
  t = time.perf_counter()
  compiled = update.lower(st, batch).compile()
  compile_s = time.perf_counter() - t
  flops = _flops(compiled)
  st, m = compiled(st, batch)
  jax.block_until_ready(m)
  t = time.perf_counter()
  for _ in range(steps):
    st, m = compiled(st, batch)
  jax.block_until_ready(m)
  step_s = (time.perf_counter() - t) / steps
  row = dict(stage=stage, global_batch=gb, step_s=step_s, examples_per_s=gb / step_s,
             flops_per_step=flops, compile_s=compile_s, dtype=mcfg.dtype)
  if profile_dir:
    _, row['profile'] = profile_update(compiled, st, batch, os.path.join(profile_dir, stage))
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
    r = bench_stage(c, stage, _STEPS.value, _PROFILE.value)
    r['mfu'] = r['flops_per_step'] / r['step_s'] / peak if peak > 0 else 0.0
    rows.append(r)
    print(f'{stage:10s} batch {r["global_batch"]:5d}  {r["examples_per_s"]:9.1f} ex/s  step '
          f'{1e3 * r["step_s"]:8.2f} ms  {r["flops_per_step"] / 1e9:8.2f} GFLOP  MFU {100 * r["mfu"]:5.1f}%  '
          f'(compile {r["compile_s"]:.1f} s)', flush=True)
    if 'profile' in r:
      pr = r['profile']
      print(f'  profile: {1e3 * pr["busy_s_per_step"]:.2f} ms busy of {1e3 * pr["wall_s_per_step"]:.2f} ms '
            f'per step; ' + ', '.join(f'{k} {100 * v["share"]:.0f}%' for k, v in pr['by_kind'].items()),
            flush=True)
      print('  by scope: ' + ', '.join(f'{k} {100 * v["share"]:.0f}%' for k, v in pr['by_scope'].items()),
            flush=True)
    if _JSON.value:  # after every stage, so a run cut short still leaves what it measured
      cli.write_json(_JSON.value, out)
  print(f'on {out["device"]}')


if __name__ == '__main__':
  cli.run(main)
