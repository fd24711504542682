"""Optimizer: AdamW with linear warmup and cosine decay, global-norm clipping, optional frozen subtrees.

One config shape for every stage (`optim_config()`), validated before any work starts.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import ml_collections
import optax


def optim_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.lr = 3e-4                # peak learning rate, reached at the end of warmup
  c.warmup_steps = 100
  c.total_steps = 10_000     # cosine decays from warmup_steps to here, then stays at end_lr
  c.end_lr_ratio = 0.01      # end_lr = lr * end_lr_ratio
  c.weight_decay = 1e-4
  c.b1 = 0.9
  c.b2 = 0.999
  c.eps = 1e-8
  c.grad_clip = 1.0          # global-norm clip; <= 0 disables it
  return c


def validate_optim_config(c) -> None:
  """Raises ValueError naming each bad field, so a run fails before compiling anything."""
  errors = []
  if not c.lr > 0:
    errors.append(f'lr must be > 0, got {c.lr!r}')
  if c.warmup_steps < 0:
    errors.append(f'warmup_steps must be >= 0, got {c.warmup_steps!r}')
  if c.total_steps <= c.warmup_steps:
    errors.append(f'total_steps ({c.total_steps}) must exceed warmup_steps ({c.warmup_steps})')
  if not 0.0 <= c.end_lr_ratio <= 1.0:
    errors.append(f'end_lr_ratio must be in [0, 1], got {c.end_lr_ratio!r}')
  if c.weight_decay < 0:
    errors.append(f'weight_decay must be >= 0, got {c.weight_decay!r}')
  if not (0.0 <= c.b1 < 1.0 and 0.0 <= c.b2 < 1.0):
    errors.append(f'b1, b2 must be in [0, 1), got {c.b1!r}, {c.b2!r}')
  if not c.eps > 0:
    errors.append(f'eps must be > 0, got {c.eps!r}')
  if errors:
    raise ValueError('invalid optimizer config: ' + '; '.join(errors))


def make_schedule(c) -> optax.Schedule:
  # Warmup starts at lr / (warmup + 1), not 0: a zero first step would be a wasted (but counted) update.
  return optax.warmup_cosine_decay_schedule(
      init_value=c.lr / (c.warmup_steps + 1), peak_value=c.lr, warmup_steps=c.warmup_steps,
      decay_steps=c.total_steps, end_value=c.lr * c.end_lr_ratio)


def decay_mask(params) -> Any:
  """Weight decay on matrices and kernels only: decaying biases and norm scales hurts and buys nothing."""
  return jax.tree.map(lambda p: getattr(p, 'ndim', 0) >= 2, params)


def make_optimizer(c, trainable: Any | Callable[[Any], Any] | None = None
                   ) -> optax.GradientTransformation:
  """AdamW + warmup/cosine + clipping.

  trainable: optional pytree of bools matching params (or a function params -> such a tree); leaves
  marked False get zero updates and no optimizer moments (e.g. a frozen stage-1 module in stage 2).
  """
  validate_optim_config(c)
  chain = []
  if c.grad_clip > 0:
    chain.append(optax.clip_by_global_norm(c.grad_clip))
  chain.append(optax.adamw(make_schedule(c), b1=c.b1, b2=c.b2, eps=c.eps,
                           weight_decay=c.weight_decay, mask=decay_mask))
  tx = optax.chain(*chain)
  if trainable is None:
    return tx

  def labels(params):
    flags = trainable(params) if callable(trainable) else trainable
    return jax.tree.map(lambda f: 'train' if f else 'frozen', flags)

  return optax.multi_transform({'train': tx, 'frozen': optax.set_to_zero()}, labels)
