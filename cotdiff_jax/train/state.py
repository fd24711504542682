"""Train state as an explicit pytree and the one pure, jitted update function shared by every stage.

The update is generic over `loss_fn(params, batch, rng) -> (loss, aux)`, where aux is a dict of
scalar metrics (may be empty). Parameters stay fp32; with a bf16 `compute_dtype` the loss sees a bf16
copy, so gradients flow back through the cast and arrive in fp32.

A non-finite loss or gradient makes the update a no-op (state returned unchanged, step not advanced)
and is reported through the metrics; `guard.check_finite` turns that into an error. Because the bad
update is never applied, whatever is saved afterwards is still the last good state.
"""
from __future__ import annotations

from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

LossFn = Callable[[Any, Any, jax.Array], tuple[jax.Array, dict]]


@flax.struct.dataclass
class TrainState:
  step: jax.Array        # i32 [], updates applied so far
  params: Any            # fp32
  ema_params: Any        # fp32, exponential moving average of params
  opt_state: Any
  rng: jax.Array         # u32 [2] raw key data (a plain array checkpoints everywhere); folded by step


def _is_typed_key(x) -> bool:
  return hasattr(x, 'dtype') and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _key_data(rng) -> jax.Array:
  if isinstance(rng, (int, np.integer)):
    rng = jax.random.key(int(rng))
  if _is_typed_key(rng):
    return jax.random.key_data(rng)
  return jnp.asarray(rng, jnp.uint32)


def _to_fp32(tree):
  return jax.tree.map(
      lambda x: jnp.asarray(x, jnp.float32) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
      else jnp.asarray(x), tree)


def cast_floating(tree, dtype):
  """Casts floating leaves only; integer leaves (embedding ids, counters) must keep their type."""
  return jax.tree.map(
      lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def make_train_state(params, optimizer: optax.GradientTransformation, rng,
                     ema_params=None) -> TrainState:
  """rng: an int seed, a typed key or raw u32 key data."""
  params = _to_fp32(params)
  # Separate buffers: params and EMA are both donated to the update, and one buffer cannot be donated twice.
  ema = jax.tree.map(jnp.copy, params if ema_params is None else _to_fp32(ema_params))
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, ema_params=ema,
                    opt_state=optimizer.init(params), rng=_key_data(rng))


def step_key(state: TrainState) -> jax.Array:
  """The step's key: a pure function of (seed, step), so a resumed run draws exactly the same noise."""
  return jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)


def _all_finite(tree) -> jax.Array:
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
            if jnp.issubdtype(x.dtype, jnp.inexact)]
  return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def _select(ok, new, old):
  return jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)


def ema_decay_at(step, ema_decay: float):
  """The EMA decay used at `step` (0-based): min(ema_decay, (1 + step) / (10 + step)).

  Without the warm-up a decay of 0.9999 still weighs the random initial weights by 0.9999^6000 = 55%
  after 6000 steps: the gpu preset's first planner release sampled pure noise for that reason.
  """
  step = jnp.asarray(step, jnp.float32)
  return jnp.minimum(jnp.float32(ema_decay), (1.0 + step) / (10.0 + step))


def make_update_fn(loss_fn: LossFn, optimizer: optax.GradientTransformation, ema_decay: float = 0.999,
                   compute_dtype=jnp.float32, schedule: optax.Schedule | None = None, mesh=None,
                   jit: bool = True, trainable: Any = None):
  """Returns update(state, batch) -> (state, metrics), jitted with the state donated.

  trainable: the optimizer's pytree of bools (optim.make_optimizer); leaves marked False enter the loss
  through stop_gradient, so their gradients are zeros that cost nothing. Without it XLA computes the
  whole backward pass of frozen parts, which the optimizer then drops: stage 2's frozen V on the
  prompt's 4,096 images a step, S and D (session 43's profile). The trained leaves' gradients, the loss
  and so the new state are the same either way; grad_norm then covers the trained leaves only (what
  clipping sees).

  metrics: loss, grad_norm (before clipping), loss_finite, grads_finite, all_finite, lr (when a
  schedule is given) and every entry of the loss's aux dict.
  mesh: when given, the new state is pinned replicated on it (batch sharding comes from the inputs).
  """
  if not 0.0 <= ema_decay < 1.0:
    raise ValueError(f'ema_decay must be in [0, 1), got {ema_decay!r}')
  compute_dtype = jnp.dtype(compute_dtype)

  def objective(params, batch, rng):
    if trainable is not None:
      params = jax.tree.map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, trainable)
    loss, aux = loss_fn(cast_floating(params, compute_dtype), batch, rng)
    return jnp.asarray(loss, jnp.float32), aux

  def update(state: TrainState, batch):
    (loss, aux), grads = jax.value_and_grad(objective, has_aux=True)(
        state.params, batch, step_key(state))
    grads = _to_fp32(grads)
    loss_finite = jnp.isfinite(loss)
    grads_finite = _all_finite(grads)
    ok = loss_finite & grads_finite
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    d = ema_decay_at(state.step, ema_decay)
    ema = jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, state.ema_params, params)
    new_state = state.replace(
        step=jnp.where(ok, state.step + 1, state.step),
        params=_select(ok, params, state.params),
        ema_params=_select(ok, ema, state.ema_params),
        opt_state=_select(ok, opt_state, state.opt_state))
    metrics = dict(aux)
    metrics.update(loss=loss, grad_norm=_global_norm(grads), loss_finite=loss_finite,
                   grads_finite=grads_finite, all_finite=ok)
    if schedule is not None:
      metrics['lr'] = jnp.asarray(schedule(state.step), jnp.float32)
    return new_state, metrics

  if not jit:
    return update
  if mesh is None:
    return jax.jit(update, donate_argnums=(0,))
  replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
  return jax.jit(update, donate_argnums=(0,), out_shardings=(replicated, replicated))


def _global_norm(tree) -> jax.Array:
  tree_norm = getattr(getattr(optax, 'tree', None), 'norm', None)   # optax >= 0.2.5
  return tree_norm(tree) if tree_norm is not None else optax.global_norm(tree)
