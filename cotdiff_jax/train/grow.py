"""Continue trained weights with an inert addition switched on (train config init_from).

Some model switches add parts that start as the model without them: `unet.attn_pos` adds a zero-
initialised projection, `unet.scene_concat` and `unet.start_concat` add input channels to E's first
convolution. Weights trained without such a switch can go on training with it: every old parameter
keeps its value, new
parameters keep their fresh (zero) initialisation, and the new input channels of `conv_in` get zero
weights, so the grown model computes exactly what the old one did until training moves it (a test
checks this). The GPU is lent rarely; growing a released planner costs a continuation, not a run from
scratch.

    grown_switches(old_model_cfg, new_model_cfg) -> names switched on
    grow_params(fresh, loaded, new_model_cfg_dict, switches) -> params
"""
from __future__ import annotations

import jax
import numpy as np

from cotdiff_jax import models as models_lib
from cotdiff_jax.nn import unet as unet_lib

# Switches (under model_config.unet) that add only parts that start inert.
GROWABLE = ('attn_pos', 'scene_concat', 'start_concat')
# The parameters each switch adds (by module name), zero-initialised; the concat switches only widen
# conv_in.
NEW_PARTS = {'attn_pos': "['pos_in']", 'scene_concat': None, 'start_concat': None}


def grown_switches(old_model: dict, new_model: dict) -> tuple[str, ...]:
  """The GROWABLE switches off (or absent) in old_model and on in new_model (model configs as dicts)."""
  on = lambda model, s: bool(models_lib.model_option(model, f'unet.{s}'))
  return tuple(s for s in GROWABLE if on(new_model, s) and not on(old_model, s))


def without_grown(model: dict, switches) -> dict:
  """model config (dict) without the given unet switches, for the compatibility check."""
  if not switches:
    return model
  unet = {k: v for k, v in dict(model.get('unet') or {}).items() if k not in switches}
  return dict(model, unet=unet)


def _input_groups(unet: dict, switches_on) -> list[tuple[str, int]]:
  """E's input channel groups in UNet's concatenation order, as (name, width): the noisy target, the
  frame (frame_concat), the scene planes, x_0 (the concat switches in switches_on)."""
  groups = [('x_t', 3)] + ([('frame', 3)] if unet['frame_concat'] else [])
  if 'scene_concat' in switches_on:
    groups.append(('scene_concat', unet_lib.SCENE_CHANNELS))
  if 'start_concat' in switches_on:
    groups.append(('start_concat', unet_lib.START_CHANNELS))
  return groups


def _offsets(groups) -> dict[str, tuple[int, int]]:
  out, at = {}, 0
  for name, width in groups:
    out[name] = (at, width)
    at += width
  return out


def _embed_conv_in(old: np.ndarray, new_shape, stem: int, old_groups, new_groups) -> np.ndarray:
  """conv_in's kernel [3, 3, stem^2 * c_old, out] placed into [3, 3, stem^2 * c_new, out]: space_to_depth
  orders input channels as (sub-pixel k, channel c) -> k * C + c, so each old group goes to its place
  among the new groups at every sub-pixel; the new groups' weights are zero."""
  c_old, c_new = sum(w for _, w in old_groups), sum(w for _, w in new_groups)
  at_new = _offsets(new_groups)
  out = np.zeros(new_shape, old.dtype)
  for k in range(stem * stem):
    for name, (o, w) in _offsets(old_groups).items():
      n = at_new[name][0]
      out[:, :, k * c_new + n:k * c_new + n + w] = old[:, :, k * c_old + o:k * c_old + o + w]
  return out


def grow_params(fresh, loaded, model: dict, switches):
  """fresh: the new model's initialised tree; loaded: the old weights (numpy); model: the new model
  config as a dict; switches: grown_switches(old, new). -> the new tree with every
  old value in place. Raises ValueError on a parameter the old weights have and the new model lacks, or a
  shape that growing does not explain."""
  paths, tree = jax.tree_util.tree_flatten_with_path(fresh)
  fresh_flat = {jax.tree_util.keystr(p): v for p, v in paths}
  old_flat = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(loaded)[0]}
  extra = sorted(set(old_flat) - set(fresh_flat))
  if extra:
    raise ValueError(f'init_from: the weights have parameters this model lacks: {extra[:5]}')
  unet = dict(model['unet'])
  stem = int(unet['stem'])
  concat_on = {s for s in ('scene_concat', 'start_concat') if models_lib.model_option(model, f'unet.{s}')}
  new_groups = _input_groups(unet, concat_on)
  old_groups = _input_groups(unet, concat_on - set(switches))
  c_new, c_old = sum(w for _, w in new_groups), sum(w for _, w in old_groups)
  new_parts = tuple(NEW_PARTS[s] for s in switches if NEW_PARTS[s])
  out = {}
  for key, f in fresh_flat.items():
    if key not in old_flat:
      if not any(part in key for part in new_parts):
        raise ValueError(f'init_from: the weights lack {key}, which growing {switches} does not add')
      out[key] = f                  # a new part: its initialisation is what makes it start inert
      continue
    w = np.asarray(old_flat[key])
    if w.shape != f.shape:
      if key.endswith("['conv_in']['kernel']") and c_old != c_new \
          and w.shape[2] == stem * stem * c_old and f.shape[2] == stem * stem * c_new:
        w = _embed_conv_in(w, f.shape, stem, old_groups, new_groups)
      else:
        raise ValueError(f'init_from: {key} has shape {w.shape} in the weights and {f.shape} here')
    out[key] = w.astype(f.dtype)
  return tree.unflatten([out[jax.tree_util.keystr(p)] for p, _ in paths])
