"""Pixel error of generated subgoals against the true next keyframe, beside copying the current frame,
split by the step's change mask (experiments/diagnostics/subgoal_error.py; docs/training.md, session 11).
Needs no metric nets, so it serves any resolution."""
from __future__ import annotations

import numpy as np


def subgoal_pixel_errors(gen_u8, true_u8, prev_u8, change_mask) -> dict:
  """Over u8 [M, V, H, W, 3] frames of the steps the oracle made and their bool [M, V, H, W] change mask
  (the rollout's id-based one), in [-1, 1] units:
    mse / copy_mse            generated (or x_k itself) against true x_{k+1}, every pixel;
    change_mse / copy_change_mse  the same on the changed pixels;
    still_mse                 generated on the other pixels (what a planner that invents objects pays)."""
  to = lambda a: np.asarray(a, np.float64) / 127.5 - 1.0
  g, t, p = to(gen_u8), to(true_u8), to(prev_u8)
  if np.shape(change_mask) != t.shape[:-1]:
    raise ValueError(f'change_mask {np.shape(change_mask)} must be the frames\' shape without channels {t.shape[:-1]}')
  changed = np.broadcast_to(np.asarray(change_mask, bool)[..., None], t.shape)
  sq, sq_copy = (g - t) ** 2, (p - t) ** 2
  mean_on = lambda a, m: float(a[m].mean()) if m.any() else float('nan')
  return dict(mse=float(sq.mean()), copy_mse=float(sq_copy.mean()),
              change_mse=mean_on(sq, changed), copy_change_mse=mean_on(sq_copy, changed),
              still_mse=mean_on(sq, ~changed), changed_fraction=float(changed.mean()), n=int(g.shape[0]))


def gate_coverage(gate_mask, change_mask) -> dict:
  """How a mask gate (planner.gate_mask) sits on the true change, over bool [M, V, H, W] masks:
    gate_fraction  the share of pixels E may draw on;
    gate_recall    the share of the truly changed pixels inside it (what the gate cannot cut away)."""
  g, c = np.asarray(gate_mask, bool), np.asarray(change_mask, bool)
  if g.shape != c.shape:
    raise ValueError(f'gate mask {g.shape} and change mask {c.shape} must have one shape')
  return dict(gate_fraction=float(g.mean()),
              gate_recall=float((g & c).sum() / c.sum()) if c.any() else float('nan'))


def patch_mask_scores(pred, truth) -> dict:
  """D's patch mask against the step's true patch targets, bool [M, V, h, w] each, pooled over steps:
    iou        |pred & truth| / |pred | truth| (0 when both are empty everywhere);
    recall     the share of truly changed patches D marks (does S find the object the step moves?);
    precision  the share of D's patches that truly change;
    pred_fraction / true_fraction  the share of patches each marks."""
  p, t = np.asarray(pred, bool), np.asarray(truth, bool)
  if p.shape != t.shape:
    raise ValueError(f'pred {p.shape} and truth {t.shape} must have one shape')
  inter, union = int((p & t).sum()), int((p | t).sum())
  ratio = lambda a, b: a / b if b else float('nan')
  return dict(iou=inter / union if union else 0.0, recall=ratio(inter, int(t.sum())),
              precision=ratio(inter, int(p.sum())), pred_fraction=float(p.mean()),
              true_fraction=float(t.mean()), n=int(p.shape[0]))
