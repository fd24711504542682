"""NaN/inf guard: stop training with an error that names the step and the culprit.

The update function already refuses to apply a non-finite step (see state.py), so raising here before
the caller's save leaves the last good checkpoint, and the state in hand, intact.
"""
from __future__ import annotations

import jax
import numpy as np


class NonFiniteError(FloatingPointError):
  """Raised when the loss or the gradients of a step are NaN or inf."""

  def __init__(self, step: int, culprits: list[str], loss: float):
    self.step, self.culprits, self.loss = step, culprits, loss
    super().__init__(
        f'non-finite {" and ".join(culprits)} at step {step} (loss={loss}); the update was not '
        'applied and nothing was saved, so the last checkpoint is the last good state. Lower the '
        'learning rate, enable gradient clipping or check the batch for NaN/inf.')


def check_finite(metrics: dict, step) -> None:
  """metrics: those of state.make_update_fn. step: the step that produced them (the state's step
  before the update). Blocks on two scalars, nothing more."""
  flags = jax.device_get({k: metrics[k] for k in ('loss_finite', 'grads_finite', 'loss')})
  culprits = [name for name, key in (('loss', 'loss_finite'), ('gradients', 'grads_finite'))
              if not bool(np.asarray(flags[key]))]
  if culprits:
    raise NonFiniteError(int(np.asarray(jax.device_get(step))), culprits, float(flags['loss']))
