"""State-grounded score: where do a (generated) image's objects stand? A probe trained on rendered images.

The probe reads the top view and, for each queried object (its shape and texture, which the episode
spec gives), predicts a heatmap over a coarse top-view grid; its peak (refined by a local soft-argmax)
maps to table xy through the top camera's convention (docs/architecture.md: row r, col c of an H x W
image has x = 0.25 + (r + 0.5) * 0.5 / H, y = -0.5 + (c + 0.5) * 1.0 / W). Training targets come from
the renderer's id images (pixels of slot k are id k + 1), so no labelling is involved.

The state-grounded score of a set of generated subgoals is the fraction of them whose every active
pickable is decoded within `tol` metres of where the reference (ground-truth) keyframe has it; objects
that look alike (one shape and texture) are matched to the reference as a group (assign_lookalikes).
Needs the 'top' view; single-view front-only runs cannot use this score.
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets
from cotdiff_jax.metrics import features as featlib

PROBE_NAME = 'benchmark-trained position probe (top view)'
DEFAULT_TOL = 0.05      # metres
STRIDE = 4              # heatmap cell = 4 x 4 pixels


class PositionProbe(nn.Module):
  """top images u8 [B, H, W, 3], queries shape/texture i32 [B, Q] -> heatmap logits [B, Q, H/4, W/4]."""
  width: int = 64

  @nn.compact
  def __call__(self, top, shape, texture):
    chex.assert_rank(top, 4)
    chex.assert_rank([shape, texture], 2)
    x = top.astype(jnp.float32) / 127.5 - 1.0
    # Full-resolution stem: an object's outline (its shape) is a few pixels wide before striding.
    x = nn.gelu(nn.Conv(self.width // 2, (3, 3), name='stem')(x))
    x = featlib.ConvTrunk((self.width // 2, self.width), name='trunk')(x)
    # Wider context after the strides: a query must tell its object from similar neighbours.
    x = nn.gelu(nn.Conv(self.width, (3, 3), kernel_dilation=(2, 2), name='context')(x))
    x = nn.Conv(self.width, (1, 1), name='key')(x)                      # [B, h, w, C]
    q = (nn.Embed(assets.NUM_SHAPES, self.width, name='shape_embed')(shape)
         + nn.Embed(assets.NUM_TEXTURES, self.width, name='texture_embed')(texture))
    q = nn.Dense(self.width, name='query')(nn.gelu(q))                  # [B, Q, C]
    # A dot product between each cell's appearance code and the queried object's code: the probe
    # learns "what does this object look like", not one map per object.
    return jnp.einsum('bhwc,bqc->bqhw', x, q) / jnp.sqrt(self.width)


def heatmap_targets(ids_top, num_queries: int):
  """Unbatched: top id image u8 [H, W] -> (target distribution [Q, h, w], visible bool [Q]).

  Query k is pickable slot k (id k + 1); a hidden object (no pixels) gets an all-zero, invisible row.
  """
  h, w = ids_top.shape
  slots = jnp.arange(num_queries)[:, None, None] + 1
  m = (ids_top[None].astype(jnp.int32) == slots).astype(jnp.float32)
  m = m.reshape(num_queries, h // STRIDE, STRIDE, w // STRIDE, STRIDE).mean(axis=(2, 4))
  total = m.sum(axis=(1, 2))
  return m / jnp.maximum(total, 1e-9)[:, None, None], total > 0


def probe_loss(net: PositionProbe, params, batch, top_index: int = 0):
  """Cross-entropy of the heatmap against the id mask, over visible active pickables."""
  top = batch['images'][:, top_index]
  # Queries are the pickable slots (padded to MAX_PICKABLE); their appearance comes from the spec.
  q = featlib.MAX_PICKABLE
  logits = net.apply({'params': params}, top, batch['shape'][:, :q], batch['texture'][:, :q])
  target, visible = jax.vmap(lambda ids: heatmap_targets(ids, q))(batch['ids'][:, top_index])
  use = visible & batch['pickable']
  logp = jax.nn.log_softmax(logits.reshape(*logits.shape[:2], -1), axis=-1)
  ce = -(target.reshape(logp.shape) * logp).sum(-1)
  loss = jnp.sum(ce * use) / jnp.maximum(use.sum(), 1)
  return loss, {'ce': loss, 'visible': use.mean()}


def _refine(logits, pr, pc, radius: int):
  """Soft-argmax of logits [..., h, w] within `radius` cells of the cells (pr, pc) -> table xy [..., 2]."""
  *lead, h, w = logits.shape
  rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing='ij')
  near = ((jnp.abs(rr - pr[..., None, None]) <= radius) & (jnp.abs(cc - pc[..., None, None]) <= radius))
  z = jnp.where(near, logits, -jnp.inf)
  p = jax.nn.softmax(z.reshape(*lead, h * w), axis=-1).reshape(*lead, h, w)
  r = (p * rr).sum((-2, -1))
  c = (p * cc).sum((-2, -1))
  (x0, x1), (y0, y1) = assets.WORKSPACE_X, assets.WORKSPACE_Y
  x = x0 + (r + 0.5) / h * (x1 - x0)
  y = y0 + (c + 0.5) / w * (y1 - y0)
  return jnp.stack([x, y], -1), near


def _argmax_cell(logits):
  *lead, h, w = logits.shape
  peak = jnp.argmax(logits.reshape(*lead, h * w), axis=-1)
  return peak // w, peak % w


def decode_xy(logits, radius: int = 2):
  """Heatmap logits [..., h, w] -> table xy [..., 2]: argmax cell, then soft-argmax within `radius`
  cells of it (a plain soft-argmax would average two look-alike objects into the space between)."""
  return _refine(logits, *_argmax_cell(logits), radius)[0]


def decode_peaks(logits, k: int, radius: int = 1):
  """Heatmap logits [..., h, w] -> the k strongest peaks as table xy [..., k, 2], strongest first:
  each is refined within `radius` cells, then its neighbourhood is masked before the next. Objects
  that look alike share one query, hence one heatmap; its peaks are their candidate places."""
  out = []
  for _ in range(k):
    xy, near = _refine(logits, *_argmax_cell(logits), radius)
    out.append(xy)
    logits = jnp.where(near, -jnp.inf, logits)
  return jnp.stack(out, -2)


def assign_lookalikes(xy, peaks, shape, texture, ref_pos, valid) -> np.ndarray:
  """Per-object decodes xy [N, Q, 2] with each group of G >= 2 valid objects of one shape and texture
  replaced by its heatmap's G strongest peaks (peaks [N, Q, >=G, 2]), matched to the group's reference
  positions (ref_pos [N, Q, 2]) at the least total distance. Nothing in an image tells such objects
  apart (a sweep's particles), so asking the probe which is which would score the slot order, not
  the image: a group is right when its objects stand where the reference has objects of that look."""
  from scipy.optimize import linear_sum_assignment
  out = np.array(xy, np.float64, copy=True)
  shape, texture, valid = np.asarray(shape), np.asarray(texture), np.asarray(valid, bool)
  for n in range(out.shape[0]):
    idx = np.flatnonzero(valid[n])
    if idx.size < 2:
      continue
    looks = np.stack([shape[n, idx], texture[n, idx]], 1)
    _, group = np.unique(looks, axis=0, return_inverse=True)
    for g in np.unique(group):
      members = idx[group.reshape(-1) == g]
      if members.size < 2:
        continue
      cand = np.asarray(peaks[n, members[0], :members.size], np.float64)
      cost = np.linalg.norm(cand[:, None] - np.asarray(ref_pos[n, members], np.float64)[None], axis=-1)
      rows, cols = linear_sum_assignment(cost)
      out[n, members[cols]] = cand[rows]
  return out


def make_decode_fn(net: PositionProbe, params, top_index: int = 0, batch_size: int = 64):
  """(images u8 [N, V, H, W, 3], shape/texture i32 [N, >=Kp][, ref_pos [N, >=Kp, >=2], valid bool
  [N, >=Kp]]) -> decoded xy f64 [N, MAX_PICKABLE, 2]. Given the reference, look-alike valid objects
  are matched to it as a group (assign_lookalikes); without it each query's own peak is its object's."""
  q = featlib.MAX_PICKABLE

  def apply_fn(im, sh, tx):
    logits = net.apply({'params': params}, im[:, top_index], sh, tx)
    return jnp.concatenate([decode_xy(logits)[..., None, :], decode_peaks(logits, q)], -2)

  apply = jax.jit(apply_fn)
  pad = lambda a, value=0: featlib._pad_axis(np.asarray(a)[:, :q], q, 1, value)

  def decode(images, shape, texture, ref_pos=None, valid=None):
    sh, tx = pad(np.asarray(shape, np.int32)), pad(np.asarray(texture, np.int32))
    out = featlib.batched_apply(apply, [np.asarray(images), sh, tx], batch_size).astype(np.float64)
    xy, peaks = out[:, :, 0], out[:, :, 1:]
    if ref_pos is None:
      return xy
    return assign_lookalikes(xy, peaks, sh, tx, pad(np.asarray(ref_pos, np.float64)[..., :2]),
                             pad(np.asarray(valid, bool), False))

  return decode


def position_errors(decoded_xy, true_pos, valid) -> np.ndarray:
  """Distances [N, Q] in metres (NaN where not valid) between decoded xy and true positions."""
  d = np.linalg.norm(np.asarray(decoded_xy)[..., :2] - np.asarray(true_pos)[..., :2], axis=-1)
  return np.where(np.asarray(valid), d, np.nan)


def subgoal_match(decoded_xy, ref_pos, valid, tol: float = DEFAULT_TOL) -> np.ndarray:
  """bool [N]: every valid object of subgoal n decoded within tol of its reference position.

  A subgoal with no valid object counts as not matched (nothing to ground it)."""
  err = position_errors(decoded_xy, ref_pos, valid)
  ok = np.where(np.asarray(valid), err <= tol, True).all(-1)
  return ok & np.asarray(valid).any(-1)


def state_grounded_score(decode_fn, images, shape, texture, ref_pos, valid,
                         tol: float = DEFAULT_TOL) -> dict:
  """Fraction of generated subgoals (images [N, V, H, W, 3]) whose objects stand where the reference
  keyframes have them (ref_pos [N, Kp, >=2], valid bool [N, Kp]: active, visible pickables)."""
  q = featlib.MAX_PICKABLE
  ref = featlib._pad_axis(np.asarray(ref_pos, np.float64)[..., :2], q, 1)
  val = featlib._pad_axis(np.asarray(valid, bool), q, 1, False)
  dec = decode_fn(images, shape, texture, ref_pos=ref, valid=val)
  match = subgoal_match(dec, ref, val, tol)
  err = position_errors(dec, ref, val)
  seen = err[np.isfinite(err)]
  hits = seen <= tol
  return dict(score=float(match.mean()), n=int(match.size), tol=tol,
              object_accuracy=float(hits.mean()) if seen.size else float('nan'),
              mean_error=float(seen.mean()) if seen.size else float('nan'), matched=match,
              object_hits=hits)
