import os

# Persistent compilation cache keeps the suite inside CI's budget across tests that compile the same
# functions; XLA flags must be set before jax is imported anywhere.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.path.join(os.path.dirname(__file__), '..', '.jax_cache'))
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0.5')
# The suite is compile-bound: XLA:CPU's backend optimisation roughly halves compile times at level 0
# (model init 22 s -> 9 s, a task rollout 44 s -> 25 s, measured 2026-12-13), and the tests' tiny batches
# barely notice the slower code. Subprocesses that train (the quickstart test) drop it again.
TEST_ONLY_XLA_FLAG = '--xla_backend_optimization_level=0'
if os.environ.get('COTDIFF_TEST_XLA_OPT', '0') != '1' and 'xla_backend_optimization_level' not in os.environ.get('XLA_FLAGS', ''):
  os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') + ' ' + TEST_ONLY_XLA_FLAG).strip()
