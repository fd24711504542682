import os

# Persistent compilation cache keeps the suite inside CI's budget across tests that compile the same
# functions; XLA flags must be set before jax is imported anywhere.
# The suite runs on the CPU (CI's machine) even where a GPU is present; JAX_PLATFORMS=cuda runs it there,
# which the GPU-only tests need.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.path.join(os.path.dirname(__file__), '..', '.jax_cache'))
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0.5')
