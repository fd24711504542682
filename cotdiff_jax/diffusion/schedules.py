"""Noise schedules and the closed-form forward process (float32 throughout).

Discrete steps t = 0 .. T-1; `alphas_cumprod[t]` is abar after t+1 noising steps, so t = 0 is the least
noisy level and abar_prev of t = 0 is 1 (a clean image). Predictions are 'eps' or 'v'
(v = sqrt(abar) eps - sqrt(1 - abar) x0).
"""
from __future__ import annotations

import math

import chex
import jax.numpy as jnp
import numpy as np
from flax import struct

PREDICTIONS = ('eps', 'v', 'x0')
SCHEDULES = ('linear', 'cosine')


@struct.dataclass
class Schedule:
  betas: jnp.ndarray           # f32 [T]
  alphas_cumprod: jnp.ndarray  # f32 [T]

  @property
  def num_steps(self) -> int:
    return self.betas.shape[0]


def _from_betas(betas: np.ndarray) -> Schedule:
  # Products in float64 on the host, stored as float32: the long cumprod loses nothing to rounding.
  abar = np.cumprod(1.0 - betas.astype(np.float64))
  return Schedule(betas=jnp.asarray(betas, jnp.float32), alphas_cumprod=jnp.asarray(abar, jnp.float32))


def linear_schedule(num_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> Schedule:
  """DDPM's linear betas, rescaled so any T spans the same noise range as T = 1000."""
  scale = 1000.0 / num_steps
  return _from_betas(np.linspace(scale * beta_start, scale * beta_end, num_steps, dtype=np.float64))


def cosine_abar(t, num_steps: int, s: float = 0.008):
  """Nichol & Dhariwal's abar at continuous time t in [0, T] (t = 0: abar = 1)."""
  f = lambda u: np.cos((u / num_steps + s) / (1 + s) * math.pi / 2) ** 2
  return f(np.asarray(t, np.float64)) / f(0.0)


def cosine_schedule(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> Schedule:
  abar = cosine_abar(np.arange(num_steps + 1), num_steps, s)
  betas = np.minimum(1.0 - abar[1:] / abar[:-1], max_beta)
  return _from_betas(betas)


def make_schedule(name: str, num_steps: int) -> Schedule:
  if name == 'linear':
    return linear_schedule(num_steps)
  if name == 'cosine':
    return cosine_schedule(num_steps)
  raise ValueError(f'schedule must be one of {SCHEDULES}, got {name!r}')


def _bcast(a, x):
  return a.reshape(a.shape + (1,) * (x.ndim - a.ndim))


def abar_at(sched: Schedule, t, x):
  """abar of steps t [B] (-1 means clean: 1.0), broadcast against x [B, ...]."""
  t = jnp.asarray(t, jnp.int32)
  a = jnp.where(t >= 0, sched.alphas_cumprod[jnp.clip(t, 0, None)], 1.0)
  return _bcast(a, x)


def q_sample(sched: Schedule, x0, t, eps):
  """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps; x0, eps [B, ...], t i32 [B]."""
  chex.assert_equal_shape([x0, eps])
  a = abar_at(sched, t, x0)
  return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * eps


def target(sched: Schedule, x0, t, eps, prediction: str):
  """What the network is trained to output."""
  if prediction == 'eps':
    return eps
  if prediction == 'v':
    a = abar_at(sched, t, x0)
    return jnp.sqrt(a) * eps - jnp.sqrt(1.0 - a) * x0
  if prediction == 'x0':
    return x0
  raise ValueError(f'prediction must be one of {PREDICTIONS}, got {prediction!r}')


def to_x0_eps(sched: Schedule, x_t, t, out, prediction: str):
  """(x0_hat, eps_hat) from a network output."""
  a = abar_at(sched, t, x_t)
  sa, s1a = jnp.sqrt(a), jnp.sqrt(1.0 - a)
  if prediction == 'eps':
    eps = out
    x0 = (x_t - s1a * eps) / sa
  elif prediction == 'v':
    x0 = sa * x_t - s1a * out
    eps = s1a * x_t + sa * out
  elif prediction == 'x0':
    # A low-variance signal (the residual target, diffusion/targets.py) is ~0 almost everywhere: predicting
    # it needs no copy of x_t through the network, which eps and v need at every noise level.
    x0 = out
    eps = (x_t - sa * x0) / s1a
  else:
    raise ValueError(f'prediction must be one of {PREDICTIONS}, got {prediction!r}')
  return x0, eps


def eps_from_x0(sched: Schedule, x_t, t, x0):
  a = abar_at(sched, t, x_t)
  return (x_t - jnp.sqrt(a) * x0) / jnp.sqrt(1.0 - a)
