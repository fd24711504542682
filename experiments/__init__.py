"""Entry points (python -m experiments.X). Importing envs first applies its XLA:CPU workaround before
any command starts a JAX backend."""
import envs as _envs  # noqa: F401
