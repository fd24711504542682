"""Cholesky factor and solve in plain JAX, swapped in for MJX's LAPACK calls while a CPU step is traced.

Why: jaxlib 0.10.x (the newest pip offers Python 3.11) runs a batched LAPACK Cholesky by splitting the
batch over XLA:CPU's intra-op thread pool and blocking until the pieces finish. When the thunk executor
runs as many independent Cholesky calls at once as the pool has threads (2 on a 2-core machine), every
thread blocks and nothing runs the pieces: the process hangs forever at 0% CPU. gdb showed both
`tf_XLAEigen` workers in `lapack_spotrf_ffi` -> `jax::ParallelBatchMap` -> `BlockingCounter::Wait`
(experiments.evaluate, 2026-12-13, three hangs in 30 min). jaxlib 0.11.1+ builds that path out, and GPU
traces never take it, so the swap only happens when the default backend is the CPU.

The loops below are O(n^3) like LAPACK and exact up to float rounding; MJX's matrices here are small
(n = the model's degrees of freedom, 24 to 36).
"""
from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp


def cholesky_lower(a):
  """L with a = L L^T for a symmetric positive-definite a [n, n] (NaN where a is not SPD, like LAPACK)."""
  n = a.shape[-1]
  idx = jnp.arange(n)

  def column(j, low):
    s = a[:, j] - low @ low[j]            # columns >= j of `low` are still zero
    d = jnp.sqrt(s[j])
    return low.at[:, j].set(jnp.where(idx > j, s / d, jnp.where(idx == j, d, 0.0)))

  return jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))


def _forward(low, b):
  """Solve low y = b (low lower-triangular; b [n] or [n, k])."""
  def row(i, y):
    return y.at[i].set((b[i] - low[i] @ y) / low[i, i])
  return jax.lax.fori_loop(0, b.shape[0], row, jnp.zeros_like(b))


def _backward(up, y):
  """Solve up x = y (up upper-triangular)."""
  n = y.shape[0]

  def row(k, x):
    i = n - 1 - k
    return x.at[i].set((y[i] - up[i] @ x) / up[i, i])
  return jax.lax.fori_loop(0, n, row, jnp.zeros_like(y))


def cho_factor(a, lower: bool = False, overwrite_a: bool = False, check_finite: bool = True):
  """jax.scipy.linalg.cho_factor's contract: (c, lower), c triangular with zeros in the other half."""
  del overwrite_a, check_finite
  a = jnp.asarray(a)
  low = jnp.vectorize(cholesky_lower, signature='(n,n)->(n,n)')(a)
  return (low if lower else jnp.swapaxes(low, -1, -2)), lower


def cho_solve(c_and_lower, b, overwrite_b: bool = False, check_finite: bool = True):
  """x with a x = b, from cho_factor's (c, lower)."""
  del overwrite_b, check_finite
  c, lower = c_and_lower
  c, b = jnp.asarray(c), jnp.asarray(b)
  low = jnp.tril(c) if lower else jnp.swapaxes(jnp.triu(c), -1, -2)
  sig = '(n,n),(n)->(n)' if b.ndim == c.ndim - 1 else '(n,n),(n,k)->(n,k)'
  solve = lambda l, rhs: _backward(l.T, _forward(l, rhs))
  return jnp.vectorize(solve, signature=sig)(low, b)


@contextlib.contextmanager
def cpu_safe():
  """While tracing on a CPU backend, MJX's jax.scipy.linalg.cho_factor / cho_solve are the ones above.

  MJX looks them up as module attributes at call time, so swapping them for the duration of a trace
  is enough; compiled code is unaffected afterwards. No-op on GPU or TPU."""
  if jax.default_backend() != 'cpu':
    yield
    return
  mod = jax.scipy.linalg
  saved = mod.cho_factor, mod.cho_solve
  mod.cho_factor, mod.cho_solve = cho_factor, cho_solve
  try:
    yield
  finally:
    mod.cho_factor, mod.cho_solve = saved
