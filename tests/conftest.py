import os

# Persistent compilation cache keeps the suite inside CI's budget across tests that compile the same
# functions; XLA flags must be set before jax is imported anywhere.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.path.join(os.path.dirname(__file__), '..', '.jax_cache'))
# 0: cache every compile, small ones too: the suite makes ~4,000 eager-op compiles of under 0.5 s each
# (~300 s in all, 2026-12-21 profile), and the two xdist workers compile many of the same ones.
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0')
