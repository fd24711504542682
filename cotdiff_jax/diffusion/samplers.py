"""DDIM (eta >= 0) and DDPM ancestral samplers under lax.scan; batched and jittable.

model_fn(x_t [B, ...], t i32 [B]) -> network output (eps or v, per `prediction`); wrap it with
`guidance.guided` for classifier-free guidance. x0 is clipped to [-1, 1] in pixel space (this model
diffuses pixels, there is no latent), and eps is recomputed from the clipped x0 so the update stays
consistent with it.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax.diffusion import schedules as sch


def timesteps(num_train_steps: int, num_sample_steps: int) -> tuple[np.ndarray, np.ndarray]:
  """Static (t, t_prev) i32 [S], from T-1 down to 0; t_prev = -1 marks the final, clean level."""
  if not 1 <= num_sample_steps <= num_train_steps:
    raise ValueError(f'sample steps must be in [1, {num_train_steps}], got {num_sample_steps}')
  ts = np.unique(np.round(np.linspace(0, num_train_steps - 1, num_sample_steps)).astype(np.int32))[::-1]
  prev = np.concatenate([ts[1:], [-1]]).astype(np.int32)
  return ts.copy(), prev


def _predict(model_fn, sched, x, t, prediction, clip):
  tb = jnp.full((x.shape[0],), t, jnp.int32)
  x0, eps = sch.to_x0_eps(sched, x, tb, model_fn(x, tb), prediction)
  if clip:
    x0 = jnp.clip(x0, -1.0, 1.0)
    eps = sch.eps_from_x0(sched, x, tb, x0)
  return x0, eps


def ddim_step(model_fn, sched, x, t, t_prev, key, eta, prediction='eps', clip=True):
  x0, eps = _predict(model_fn, sched, x, t, prediction, clip)
  a = sch.abar_at(sched, jnp.full((x.shape[0],), t), x)
  ap = sch.abar_at(sched, jnp.full((x.shape[0],), t_prev), x)
  sigma = eta * jnp.sqrt((1 - ap) / (1 - a)) * jnp.sqrt(jnp.clip(1 - a / ap, 0.0, None))
  noise = jax.random.normal(key, x.shape, x.dtype)
  dir_coef = jnp.sqrt(jnp.clip(1 - ap - sigma ** 2, 0.0, None))
  return jnp.sqrt(ap) * x0 + dir_coef * eps + sigma * noise, x0


def ddim_sample(model_fn, sched, x_T, key, num_steps: int, eta: float = 0.0, prediction: str = 'eps',
                clip: bool = True, return_x0s: bool = False):
  """x_T [B, ...] standard normal -> samples [B, ...] (and the x0 estimate of every step [S, B, ...])."""
  ts, prev = timesteps(sched.num_steps, num_steps)
  keys = jax.random.split(key, len(ts))

  def body(x, inp):
    t, tp, k = inp
    x, x0 = ddim_step(model_fn, sched, x, t, tp, k, eta, prediction, clip)
    return x, (x0 if return_x0s else None)

  x, x0s = jax.lax.scan(body, x_T, (jnp.asarray(ts), jnp.asarray(prev), keys))
  return (x, x0s) if return_x0s else x


def ddpm_sample(model_fn, sched, x_T, key, num_steps: int | None = None, prediction: str = 'eps',
                clip: bool = True):
  """Ancestral sampling from the posterior q(x_prev | x_t, x0_hat). num_steps None = all T steps;
  fewer steps use the respaced betas 1 - abar_t / abar_prev (the same process on a coarser grid)."""
  ts, prev = timesteps(sched.num_steps, num_steps or sched.num_steps)
  keys = jax.random.split(key, len(ts))

  def body(x, inp):
    t, tp, k = inp
    x0, _ = _predict(model_fn, sched, x, t, prediction, clip)
    a = sch.abar_at(sched, jnp.full((x.shape[0],), t), x)
    ap = sch.abar_at(sched, jnp.full((x.shape[0],), tp), x)
    beta = 1 - a / ap
    mean = (jnp.sqrt(ap) * beta / (1 - a)) * x0 + (jnp.sqrt(1 - beta) * (1 - ap) / (1 - a)) * x
    var = beta * (1 - ap) / (1 - a)
    x = mean + jnp.sqrt(var) * jax.random.normal(k, x.shape, x.dtype)
    return x, None

  x, _ = jax.lax.scan(body, x_T, (jnp.asarray(ts), jnp.asarray(prev), keys))
  return x
