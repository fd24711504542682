"""Losses: the stage-1 mask pretext loss and the stage-2 bi-directional denoising loss (paper Eq. 2).

Eq. 2 is read with the paper's prose, not its shifted index: ONE alignment token z_align^i = S(x_0, x_i, P)
serves both directions, and x_i is a frame that exists when planning.
  forward : E(noisy x_{i+1} | cond x_i,     z_align^i, P, direction 0)
  backward: E(noisy x_i     | cond x_{i+1}, z_align^i, P, direction 1)
So the forward prediction sees x_{i+1} only through its noised input (tests check the gradient).

The training loss that sums the terms (and the ablation switches) is train.stages.make_diffusion_loss.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from cotdiff_jax.diffusion import guidance, schedules as sch, targets
from cotdiff_jax.nn import vision


def mask_loss(logits, change_mask, patch: int, weight=None):
  """BCE of D's logits [B, V, h, w] against the patch targets of pixel change masks bool [B, V, H, W]
  (vision.patch_change_target), and the patch IoU of logits > 0. Returns (loss, metrics)."""
  target = vision.patch_change_target(change_mask, patch)
  bce = optax.sigmoid_binary_cross_entropy(logits, target).mean(axis=(1, 2, 3))
  w = jnp.ones_like(bce) if weight is None else weight.astype(jnp.float32)
  loss = (bce * w).sum() / jnp.maximum(w.sum(), 1.0)
  pred = logits > 0
  hit = target > 0.5
  inter = ((pred & hit).sum(axis=(1, 2, 3)) * w).sum()
  union = ((pred | hit).sum(axis=(1, 2, 3)) * w).sum()
  return loss, {'mask_bce': loss, 'mask_iou': inter / jnp.maximum(union, 1.0)}


def eq2_output(models, params, cond, x_t, t, cond_frame, direction: int, drop=None):
  """E's output for one direction of Eq. 2: noisy x_t, conditioned on cond_frame (x_i forward, x_{i+1}
  backward), one models.Condition for both directions (z_align^i = S(x_0, x_i, P))."""
  return models.unet_cond(params, x_t, t, cond_frame, cond, direction, drop)


def weighted_mse(pred, target, weight=None):
  """Mean squared error of [B, V, H, W, C] arrays, each pixel weighted by weight [B, V, H, W] (None = the
  plain mean); normalised by the weights, so scaling them changes nothing."""
  se = jnp.mean((pred.astype(jnp.float32) - target) ** 2, axis=-1)
  if weight is None:
    return jnp.mean(se)
  w = weight.astype(jnp.float32)
  return jnp.sum(se * w) / jnp.maximum(jnp.sum(w), 1e-6)


def eq2_term(models, params, cond, clean, cond_frame, direction: int, t, key, weight=None):
  """One term of Eq. 2, the one used in training: noise the target `clean` (x_{i+1} forward, x_i backward;
  a residual against cond_frame when the config says so) at timesteps t [B], drop conditions for
  guidance, and return the (pixel-weighted: `weighted_mse`) mean squared error on the config's
  prediction target (eps / v / x0)."""
  d = models.cfg.diffusion
  k_eps, k_drop = jax.random.split(key)
  x = targets.encode(clean, cond_frame, targets.is_residual(d))
  eps = jax.random.normal(k_eps, x.shape, jnp.float32)
  x_t = sch.q_sample(models.schedule, x, t, eps)
  drop = guidance.sample_cond_drop(k_drop, x.shape[0], d.cond_dropout)
  out = eq2_output(models, params, cond, x_t.astype(cond.z_align.dtype), t, cond_frame, direction, drop)
  return weighted_mse(out, sch.target(models.schedule, x, t, eps, d.prediction), weight)


def eq2_predictions(models, params, x0, xi, xnext, prompt, t, xt_fwd, xt_bwd=None):
  """Both directions' outputs from given noisy inputs (for checks and diagnostics). -> (fwd, bwd|None)."""
  cond = models.condition(params, x0, xi, prompt)
  out_fwd = eq2_output(models, params, cond, xt_fwd, t, xi, 0)
  out_bwd = None if xt_bwd is None else eq2_output(models, params, cond, xt_bwd, t, xnext, 1)
  return out_fwd, out_bwd
