"""What E denoises: the next frame itself, or its change from the conditioning frame (`residual`).

A subgoal differs from the current frame x_i by the one or two objects a primitive moves. Diffusing the
frame asks the network to rebuild every unchanged pixel from noise through its frame-concat input; a
small UNet learns that slowly (docs/training.md, the overfit diagnostic: x0 estimates worse than copying
x_i). Diffusing r = (x_target - x_cond) / 2, which lies in [-1, 1] like an image and is zero wherever
nothing moves, makes copying free: the sample is x_cond + 2 r, clipped to the image range.

Images here are f32 in [-1, 1] (layers.to_unit_range).
"""
from __future__ import annotations

import jax.numpy as jnp

from cotdiff_jax.nn import layers


def is_residual(diffusion_cfg) -> bool:
  # .get: model configs saved before the option existed (checkpoint and release metadata) diffused frames.
  return bool(diffusion_cfg.get('residual', False))


def encode(target, cond_frame, residual: bool):
  """The clean signal the network learns to denoise, f32 in [-1, 1], from the frame it should produce."""
  x = layers.to_unit_range(target)
  if not residual:
    return x
  return 0.5 * (x - layers.to_unit_range(cond_frame))


def decode(sample, cond_frame, residual: bool):
  """The generated frame, f32 in [-1, 1], from a sample of the signal `encode` defines."""
  if not residual:
    return sample
  return jnp.clip(layers.to_unit_range(cond_frame) + 2.0 * sample, -1.0, 1.0)
