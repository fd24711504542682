"""The MJX tabletop benchmark (envs/tabletop) and its batched oracle rollouts (envs/rollout.py)."""
import os


def _avoid_xla_cpu_pool_hang() -> None:
  """XLA:CPU's multi-threaded Eigen pool can wedge on large vmapped graphs: every worker idle, the
  caller blocked in block_until_ready forever (seen here in evaluate and generate_data on 2 cores,
  gdb stacks in docs/benchmarks.md; public reports: PyAutoLabs/PyAutoFit#1528). The flag only changes
  CPU computations; it must be set before the first JAX backend starts, which package import precedes.
  It did not stop a second wedge (jaxlib 0.10's batched LAPACK Cholesky blocking inside the same pool):
  envs/tabletop/linalg.py handles that one.
  COTDIFF_XLA_CPU_MULTI_THREAD_EIGEN=1 keeps XLA's default."""
  if os.environ.get('COTDIFF_XLA_CPU_MULTI_THREAD_EIGEN') == '1':
    return
  flags = os.environ.get('XLA_FLAGS', '')
  if 'xla_cpu_multi_thread_eigen' not in flags:
    os.environ['XLA_FLAGS'] = (flags + ' --xla_cpu_multi_thread_eigen=false').strip()


_avoid_xla_cpu_pool_hang()
