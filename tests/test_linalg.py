"""envs/tabletop/linalg.py: the plain-JAX Cholesky swapped in for MJX's LAPACK calls on CPU, against
jax.scipy.linalg (the reference), batched as the rollouts batch it."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.tabletop import linalg


def spd(n, batch=3, seed=0):
  x = np.random.default_rng(seed).normal(size=(batch, n, n)).astype(np.float32)
  return x @ np.swapaxes(x, -1, -2) + n * np.eye(n, dtype=np.float32)


@pytest.mark.parametrize('n', [1, 30])
@pytest.mark.parametrize('lower', [False, True])
def test_factor_and_solve_match_lapack(n, lower):
  a = spd(n)
  b = np.random.default_rng(1).normal(size=(3, n)).astype(np.float32)
  bm = np.random.default_rng(2).normal(size=(3, n, 2)).astype(np.float32)
  ref_c = jax.vmap(lambda m: jax.scipy.linalg.cho_factor(m, lower=lower)[0])(a)
  got_c, got_lower = jax.vmap(lambda m: linalg.cho_factor(m, lower=lower), out_axes=(0, None))(a)
  tri = jnp.tril if lower else jnp.triu
  assert got_lower == lower
  np.testing.assert_allclose(got_c, tri(ref_c), rtol=1e-5, atol=1e-5)
  assert float(jnp.abs(got_c - tri(got_c)).max()) == 0.0           # the other half is zero
  for rhs in (b, bm):
    ref = jax.vmap(lambda m, v: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(m, lower=lower), v))(a, rhs)
    got = jax.vmap(lambda m, v: linalg.cho_solve(linalg.cho_factor(m, lower=lower), v))(a, rhs)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)


def test_not_positive_definite_gives_nan_like_lapack():
  c, _ = linalg.cho_factor(-jnp.eye(3))
  assert bool(jnp.isnan(c).any())


def test_cpu_safe_swaps_only_during_the_block():
  before = jax.scipy.linalg.cho_factor
  with linalg.cpu_safe():
    inside = jax.scipy.linalg.cho_factor
  assert jax.scipy.linalg.cho_factor is before
  assert inside is (linalg.cho_factor if jax.default_backend() == 'cpu' else before)
