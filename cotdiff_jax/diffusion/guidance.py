"""Classifier-free guidance with nested condition sets, all guided passes batched into ONE call.

Conditions that can be dropped (cfg.diffusion.conditions order): COND_NAMES = (frame, align, prompt).
A guidance spec is a list of drop patterns from most dropped to none, patterns[0] .. patterns[K]
(bool [K+1, 3], True = dropped, the last one all False), and K weights. The guided prediction is

  out = e_0 + sum_k w_k (e_k - e_{k-1}),   e_k = model(x, patterns[k])

e.g. SuSIE's two-way form: patterns = [all dropped, (align, prompt) dropped, none], weights
(w_context, w_prompt). With every weight 1 the sum telescopes to e_K, the plain conditional prediction.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

COND_NAMES = ('frame', 'align', 'prompt')


def drop_patterns(levels) -> np.ndarray:
  """levels: a sequence of tuples of condition names dropped at each level -> bool [K+1, 3]."""
  out = np.zeros((len(levels), len(COND_NAMES)), bool)
  for i, names in enumerate(levels):
    for n in names:
      if n not in COND_NAMES:
        raise ValueError(f'unknown condition {n!r}; allowed: {COND_NAMES}')
      out[i, COND_NAMES.index(n)] = True
  if out[-1].any():
    raise ValueError('the last guidance level must drop nothing (the conditional prediction)')
  return out


def guided(model_fn, patterns, weights):
  """Wraps model_fn(x [N, ...], t [N], drop bool [N, 3]) -> out into guided_fn(x [B, ...], t [B]).

  The K+1 passes run as one batch of (K+1)*B, so guidance costs one (larger) network call per step.
  """
  patterns = jnp.asarray(patterns, bool)
  weights = jnp.asarray(weights, jnp.float32)
  k1 = patterns.shape[0]
  chex.assert_shape(weights, (k1 - 1,))

  def fn(x, t):
    b = x.shape[0]
    xs = jnp.concatenate([x] * k1, 0)
    ts = jnp.concatenate([t] * k1, 0)
    drop = jnp.repeat(patterns, b, axis=0)
    outs = model_fn(xs, ts, drop).reshape((k1, b) + x.shape[1:])
    w = weights.reshape((-1,) + (1,) * x.ndim)
    return outs[0] + jnp.sum(w * (outs[1:] - outs[:-1]), axis=0)

  return fn


def sample_cond_drop(key, batch: int, cond_dropout) -> jax.Array:
  """bool [B, 3]: each condition dropped with its own probability, or all with probability 'all'."""
  k_each, k_all = jax.random.split(key)
  probs = jnp.array([float(cond_dropout.get(n, 0.0)) for n in COND_NAMES], jnp.float32)
  each = jax.random.uniform(k_each, (batch, len(probs))) < probs
  every = jax.random.uniform(k_all, (batch, 1)) < float(cond_dropout.get('all', 0.0))
  return each | every
