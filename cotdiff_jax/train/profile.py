"""Where a compiled update's time goes, from a jax.profiler trace: each XLA op's time, grouped by what
the compiled HLO says the op is and by the model scope its metadata names (experiments.bench_train
--profile, experiments.diagnostics.profile_summary; docs/benchmarks.md, session 43)."""
from __future__ import annotations

import glob
import gzip
import json
import os
import re
import time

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
  levels deep without the jit / jvp / transpose wrappers, from the Flax module's method or class
  ('denoise/unet/mid_attn' for Planner.denoise, 'GoalPolicy/ConvTorso_0'), or 'other' (the optimizer,
  the loss's arithmetic)."""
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
  models = [i for i, q in enumerate(parts) if q[0].isupper()]   # 'Planner.denoise' or 'GoalPolicy'
  if not models:
    return 'other'
  i = models[0]
  return '/'.join([parts[i].split('.', 1)[-1]] + parts[i + 1:i + 3])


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


def describe(summary: dict) -> list[str]:
  """profile_summary as printable lines: busy against wall time, the time by kind and by scope, the
  slowest ops."""
  lines = [f'{1e3 * summary["busy_s_per_step"]:.2f} ms busy of {1e3 * summary["wall_s_per_step"]:.2f} ms '
           f'per step, {summary["ops_timed"]} ops']
  for name in ('by_kind', 'by_scope'):
    lines.append(name.replace('_', ' ') + ':')
    lines += [f'  {1e3 * v["s_per_step"]:7.2f} ms  {100 * v["share"]:5.1f}%  {k}' for k, v in summary[name].items()]
  lines.append('slowest ops:')
  lines += [f'  {1e3 * t["s_per_step"]:7.2f} ms  {100 * t["share"]:5.1f}%  {t["kind"]:18s} {t["scope"]:40s} '
            f'{t["op"]}' for t in summary['top_ops']]
  return lines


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
