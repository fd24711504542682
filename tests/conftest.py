import os

# Persistent compilation cache keeps the suite inside CI's budget across tests that compile the same
# functions; XLA flags must be set before jax is imported anywhere.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.path.join(os.path.dirname(__file__), '..', '.jax_cache'))
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0.5')

# The longest tests go first (longest-processing-time-first): with `-n 2`, xdist hands tests out in
# collection order, and a 3-minute test collected last leaves one worker idle while it runs. Measured
# on a clean clone (2026-12-14, session 7): these are the slowest tests, 50-210 s each. test_metric_nets
# and test_evaluate stay in place: their module fixtures would run once per worker if their tests were
# dealt out to both.
_SLOW_FIRST = (
    'tests/test_quickstart.py',
    'tests/test_training.py::test_a_few_steps_lower_the_loss_on_a_fixed_batch',
    'tests/test_env.py::test_oracle_solves_a_small_batch_of_every_task',
    'tests/test_render.py::test_shapes_are_distinguishable_in_the_top_view',
)


def pytest_collection_modifyitems(config, items):
  def rank(item):
    for i, prefix in enumerate(_SLOW_FIRST):
      if item.nodeid.startswith(prefix):
        return i
    return len(_SLOW_FIRST)
  items.sort(key=rank)  # stable: the order within each rank is kept
