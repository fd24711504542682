"""Losses: the stage-1 mask pretext loss and the stage-2 bi-directional denoising loss (paper Eq. 2).

Eq. 2 is read with the paper's prose, not its shifted index: ONE alignment token z_align^i = S(x_0, x_i, P)
serves both directions, and x_i is a frame that exists when planning.
  forward : E(noisy x_{i+1} | cond x_i,     z_align^i, P, direction 0)
  backward: E(noisy x_i     | cond x_{i+1}, z_align^i, P, direction 1)
So the forward prediction sees x_{i+1} only through its noised input (tests check the gradient).

Batch fields (B leading): x0, xi, xnext [B, V, H, W, 3] (u8, or float in [-1, 1]); the prompt as a
models.Prompt; weight f32 [B] (0 for padding pairs) or None.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from cotdiff_jax.diffusion import guidance, schedules as sch, targets
from cotdiff_jax.nn import layers, vision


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


def eq2_predictions(models, params, x0, xi, xnext, prompt, t, xt_fwd, xt_bwd, drop_fwd=None, drop_bwd=None):
  """Network outputs of both directions from given noisy inputs. -> (out_fwd, out_bwd) f32."""
  cond = models.condition(params, x0, xi, prompt)
  args = (cond.z_align, cond.prompt_tokens, cond.prompt_mask)
  out_fwd = models.unet_apply(params, xt_fwd, t, xi, *args, 0, drop_fwd)
  out_bwd = None
  if xt_bwd is not None:
    out_bwd = models.unet_apply(params, xt_bwd, t, xnext, *args, 1, drop_bwd)
  return out_fwd, out_bwd


def diffusion_loss(models, params, batch: dict, prompt, key, bidirectional: bool | None = None):
  """Mean-squared error on the eps / v target, forward (+ backward). Returns (loss, metrics)."""
  d = models.cfg.diffusion
  bidirectional = d.bidirectional if bidirectional is None else bidirectional
  sched = models.schedule
  x0, xi, xnext = batch['x0'], batch['xi'], batch['xnext']
  b = xi.shape[0]
  k_t, k_ef, k_eb, k_df, k_db = jax.random.split(key, 5)
  t = jax.random.randint(k_t, (b,), 0, sched.num_steps)
  residual = targets.is_residual(d)
  tgt_fwd = targets.encode(xnext, xi, residual)
  tgt_bwd = targets.encode(xi, xnext, residual)
  eps_f = jax.random.normal(k_ef, tgt_fwd.shape)
  eps_b = jax.random.normal(k_eb, tgt_bwd.shape)
  xt_f = sch.q_sample(sched, tgt_fwd, t, eps_f)
  xt_b = sch.q_sample(sched, tgt_bwd, t, eps_b) if bidirectional else None
  drop_f = guidance.sample_cond_drop(k_df, b, d.cond_dropout)
  drop_b = guidance.sample_cond_drop(k_db, b, d.cond_dropout)
  out_f, out_b = eq2_predictions(models, params, x0, xi, xnext, prompt, t, xt_f, xt_b, drop_f, drop_b)
  w = jnp.ones((b,), jnp.float32) if batch.get('weight') is None else batch['weight'].astype(jnp.float32)
  norm = jnp.maximum(w.sum(), 1.0)

  def mse(out, x_clean, eps):
    err = jnp.mean((out - sch.target(sched, x_clean, t, eps, d.prediction)) ** 2, axis=(1, 2, 3, 4))
    return (err * w).sum() / norm

  loss_f = mse(out_f, tgt_fwd, eps_f)
  metrics = {'loss_forward': loss_f}
  loss = loss_f
  if bidirectional:
    loss_b = mse(out_b, tgt_bwd, eps_b)
    metrics['loss_backward'] = loss_b
    loss = loss + loss_b
  metrics['loss'] = loss
  return loss, metrics
