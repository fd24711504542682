"""CoTDiffusion in JAX/Flax: encoders, alignment S, mask predictor D, the frame-concat DDPM E, the
policy F, training and evaluation (docs/architecture.md)."""
import envs as _envs  # noqa: F401  (its import applies the XLA:CPU thread-pool workaround first)
