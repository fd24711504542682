"""FID features of keyframes: Inception-v3 from a user-supplied weights file, else a benchmark-trained net.

Inception-v3 weights cannot be downloaded here, so by default FID uses `FeatureNet`, a small conv net
trained on the benchmark's own keyframes (see experiments/train_metric_nets.py) to predict which shapes
and textures a scene holds and where the top view is occupied; its penultimate layer is the feature.
Every table that reports such an FID must name it FEATURE_NAME, never "FID (Inception)".

Inputs everywhere: uint8 keyframes [N, V, H, W, 3] (V views in the env config's order).

Keyframe tables (`keyframe_table`) turn rollout chains (envs/rollout.py, docs/data_format.md) into one
row per valid keyframe, with slot arrays padded to MAX_SLOTS so that tasks of different families mix.
"""
from __future__ import annotations

import os
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets

FEATURE_NAME = 'benchmark-trained features, not Inception'
INCEPTION_NAME = 'Inception-v3 (user-supplied weights)'
MAX_SLOTS = 12          # the largest family's slot count (reasoning: 6 pickable + 6 fixture)
MAX_PICKABLE = 6
OCC_GRID = (8, 16)      # top-view occupancy cells the feature net predicts (rows x, cols y)


# ------------------------------------------------------------------------------------ keyframe table

def _pad_axis(x, size: int, axis: int, value=0):
  pad = size - x.shape[axis]
  if pad < 0:
    raise ValueError(f'axis {axis} of shape {x.shape} exceeds {size}')
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, pad)
  return np.pad(x, widths, constant_values=value)


def keyframe_table(chain: dict, only_success: bool = True, with_bank: bool = True,
                   episode_offset: int = 0) -> dict:
  """Rollout chain (leading episode axis E) -> one row per valid keyframe, numpy.

  Rows: images u8 [M, V, H, W, 3], ids u8 [M, V, H, W], shape/texture i32 [M, MAX_SLOTS],
  active bool [M, MAX_SLOTS], pos f32 [M, MAX_PICKABLE, 3], pickable bool [M, MAX_PICKABLE] (active
  pickables), episode i32 [M], step i32 [M] (keyframe index), last bool [M] (final valid keyframe),
  plus per-row prompt arrays (prompt_tokens, prompt_img_ref, prompt_mask, and with_bank: bank_images,
  bank_mask; large: leave them out and use instruction.episode_pairs_from_chain for the prompts).
  Episode ids are chain indices + episode_offset (give each chain its own range when mixing).
  """
  c = {k: np.asarray(v) for k, v in chain.items()}
  e, n1 = c['frame_valid'].shape
  keep_ep = c['success'] if only_success else np.ones((e,), bool)
  valid = c['frame_valid'] & keep_ep[:, None]
  ep, step = np.nonzero(valid)
  last_idx = np.maximum(c['frame_valid'].sum(1) - 1, 0)
  kp = c['obj_pos'].shape[2]
  bank = c['bank_images']
  out = {
      'images': c['frames'][ep, step], 'ids': c['frame_ids'][ep, step],
      'shape': _pad_axis(c['shape'], MAX_SLOTS, 1)[ep].astype(np.int32),
      'texture': _pad_axis(c['texture'], MAX_SLOTS, 1)[ep].astype(np.int32),
      'active': _pad_axis(c['active'], MAX_SLOTS, 1, False)[ep],
      'pos': _pad_axis(c['obj_pos'], MAX_PICKABLE, 2)[ep, step].astype(np.float32),
      'pickable': _pad_axis(c['active'][:, :kp], MAX_PICKABLE, 1, False)[ep],
      'episode': (ep + episode_offset).astype(np.int32), 'step': step.astype(np.int32), 'last': step == last_idx[ep],
      'prompt_tokens': c['prompt_tokens'][ep], 'prompt_img_ref': c['prompt_img_ref'][ep],
      'prompt_mask': c['prompt_mask'][ep],
  }
  if with_bank:
    out['bank_images'] = _pad_axis(bank, 1 + MAX_SLOTS, 1)[ep]
    out['bank_mask'] = _pad_axis(c['bank_mask'], 1 + MAX_SLOTS, 1, False)[ep]
  # Slot order is the family's own (pickables 0..Kp-1, then fixtures), as in the id images (k + 1).
  out['num_pickable'] = np.full((ep.size,), kp, np.int32)
  return out


def concat_tables(tables, renumber: bool = True) -> dict:
  tables = list(tables)
  shapes = {k: tuple(t[k].shape[1:]) for t in tables for k in t}
  for t in tables:
    for key in t:
      if tuple(t[key].shape[1:]) != shapes[key]:
        raise ValueError(f'field {key!r}: shapes differ between tables ({t[key].shape[1:]} vs '
                         f'{shapes[key]}); build all tables at one resolution and prompt length')
  offset, parts = 0, []
  for t in tables:
    t = dict(t)
    if renumber:
      t['episode'] = t['episode'] + offset
    offset = int(t['episode'].max()) + 1 if t['episode'].size else offset
    parts.append(t)
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def split_by_episode(table: dict, held_out_fraction: float, seed: int = 0) -> tuple[dict, dict]:
  """(train, held-out) with whole episodes on one side, so validation never sees a training scene."""
  eps = np.unique(table['episode'])
  rng = np.random.default_rng(seed)
  held = rng.permutation(eps)[: max(1, int(round(held_out_fraction * eps.size)))]
  is_held = np.isin(table['episode'], held)
  take = lambda m: {k: v[m] for k, v in table.items()}
  return take(~is_held), take(is_held)


# -------------------------------------------------------------------------------------- building blocks

def to_unit(images):
  """u8 [..., V, H, W, 3] -> f32 [..., H, W, 3V] in [-1, 1]: views stacked as channels (same H x W)."""
  x = images.astype(jnp.float32) / 127.5 - 1.0
  *lead, v, h, w, c = x.shape
  x = jnp.moveaxis(x, -4, -2)                       # [..., H, W, V, 3]
  return x.reshape(*lead, h, w, v * c)


class ConvTrunk(nn.Module):
  """Strided 3x3 convs: [B, H, W, C] -> [B, H / 2^n, W / 2^n, widths[-1]]."""
  widths: tuple[int, ...]

  @nn.compact
  def __call__(self, x):
    for i, w in enumerate(self.widths):
      x = nn.Conv(w, (3, 3), strides=(2, 2), name=f'conv{i}')(x)
      x = nn.GroupNorm(num_groups=min(8, w), name=f'norm{i}')(x)
      x = nn.gelu(x)
    return x


def targets_of(ids_top, shape, texture, active):
  """Feature-net targets (unbatched): multi-hot shapes [S], textures [T], top occupancy [gr * gc]."""
  sh = jnp.zeros((assets.NUM_SHAPES,), jnp.float32).at[shape].max(active.astype(jnp.float32))
  tx = jnp.zeros((assets.NUM_TEXTURES,), jnp.float32).at[texture].max(active.astype(jnp.float32))
  h, w = ids_top.shape
  gr, gc = OCC_GRID
  occ = (ids_top > 0).reshape(gr, h // gr, gc, w // gc).any(axis=(1, 3))
  return sh, tx, occ.reshape(-1).astype(jnp.float32)


class FeatureNet(nn.Module):
  """Keyframes u8 [B, V, H, W, 3] -> (features [B, D], logits dict). Features = penultimate layer."""
  widths: tuple[int, ...] = (32, 64, 128, 128)
  feature_dim: int = 128

  @nn.compact
  def __call__(self, images):
    chex.assert_rank(images, 5)
    x = ConvTrunk(self.widths, name='trunk')(to_unit(images))
    x = x.reshape(x.shape[0], -1)                   # keep layout: positions matter for FID here
    feat = nn.LayerNorm(name='feat_norm')(nn.gelu(nn.Dense(self.feature_dim, name='feat')(x)))
    gr, gc = OCC_GRID
    logits = {'shape': nn.Dense(assets.NUM_SHAPES, name='shape_head')(feat),
              'texture': nn.Dense(assets.NUM_TEXTURES, name='texture_head')(feat),
              'occupancy': nn.Dense(gr * gc, name='occupancy_head')(feat)}
    return feat, logits


def feature_loss(net: FeatureNet, params, batch) -> tuple[jax.Array, dict]:
  """Mean binary cross-entropy over the three multi-label heads (batch from a keyframe table)."""
  _, logits = net.apply({'params': params}, batch['images'])
  top = batch['ids'][:, 0]
  sh, tx, occ = jax.vmap(targets_of)(top, batch['shape'], batch['texture'], batch['active'])
  bce = lambda lg, y: jnp.maximum(lg, 0) - lg * y + jnp.log1p(jnp.exp(-jnp.abs(lg)))
  # Class-balanced: most labels are 0 (few shapes, few occupied cells), and an unweighted loss is
  # happy predicting "nothing anywhere", which would leave the features blind to layout.
  def balanced(lg, y):
    pos = jnp.sum(bce(lg, y) * y) / jnp.maximum(y.sum(), 1.0)
    neg = jnp.sum(bce(lg, y) * (1 - y)) / jnp.maximum((1 - y).sum(), 1.0)
    return 0.5 * (pos + neg)
  parts = {'shape': balanced(logits['shape'], sh), 'texture': balanced(logits['texture'], tx),
           'occupancy': balanced(logits['occupancy'], occ)}
  acc = {f'{k}_acc': jnp.mean((logits[k] > 0) == (y > 0.5))
         for k, y in (('shape', sh), ('texture', tx), ('occupancy', occ))}
  return sum(parts.values()) / 3.0, {**parts, **acc}


def check_resolution(views_count: int, height: int, width: int, depth: int) -> None:
  gr, gc = OCC_GRID
  if height % gr or width % gc or height % (2 ** depth) or width % (2 ** depth):
    raise ValueError(f'image {height}x{width} must be a multiple of the occupancy grid {OCC_GRID} and '
                     f'of 2^{depth}')
  del views_count


# --------------------------------------------------------------------------------------- extraction

def batched_apply(fn, arrays, batch_size: int = 64) -> np.ndarray:
  """Apply a jitted fn over the first axis in fixed-size chunks (the last one padded: one compile)."""
  n = arrays[0].shape[0]
  if n == 0:
    raise ValueError('no rows')
  out = []
  for s in range(0, n, batch_size):
    chunk = [a[s:s + batch_size] for a in arrays]
    m = chunk[0].shape[0]
    chunk = [_pad_axis(np.asarray(a), batch_size, 0) if m < batch_size else a for a in chunk]
    out.append(np.asarray(fn(*chunk))[:m])
  return np.concatenate(out)


def make_feature_fn(net: FeatureNet, params, batch_size: int = 64):
  """images u8 [N, V, H, W, 3] -> features f64 [N, D] with the frozen benchmark-trained net."""
  apply = jax.jit(lambda im: net.apply({'params': params}, im)[0])

  def features(images):
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 5 or images.shape[-1] != 3:
      raise ValueError(f'keyframes must be uint8 [N, V, H, W, 3], got {images.dtype} {images.shape}')
    return batched_apply(apply, [images], batch_size).astype(np.float64)

  return features


# ------------------------------------------------------------------------------------- Inception-v3

INCEPTION_FORMAT_DOC = """\
Inception-v3 weights file: a numpy .npz whose keys are torchvision's `inception_v3` state_dict names
(e.g. 'Conv2d_1a_3x3.conv.weight' [32, 3, 3, 3] in OIHW order, 'Conv2d_1a_3x3.bn.running_mean', ...,
every BasicConv2d as '<name>.conv.weight' plus '<name>.bn.{weight,bias,running_mean,running_var}').
Convert once, elsewhere, with: np.savez(path, **{k: v.numpy() for k, v in model.state_dict().items()}).
The 2048-d pool features (before the classifier) are used; fc.* keys are ignored.
"""


def load_inception_npz(path: str) -> dict[str, np.ndarray]:
  """The user's Inception-v3 weights (format: INCEPTION_FORMAT_DOC). Never downloads anything."""
  if not path or not os.path.isfile(path):
    raise FileNotFoundError(
        f'Inception-v3 weights file {path!r} not found. Nothing is downloaded: supply the file, or '
        f'omit it to use the {FEATURE_NAME!r} network.\n' + INCEPTION_FORMAT_DOC)
  with np.load(path, allow_pickle=False) as z:
    weights = {k: np.asarray(z[k]) for k in z.files}
  missing = [k for k in ('Conv2d_1a_3x3.conv.weight', 'Mixed_7c.branch_pool.conv.weight') if k not in weights]
  if missing:
    raise ValueError(f'{path}: not an Inception-v3 state_dict npz, missing {missing}.\n' + INCEPTION_FORMAT_DOC)
  return weights


def _basic_conv(w: dict, name: str, x, stride=1, padding='VALID'):
  """torchvision BasicConv2d (conv without bias, batch norm eps 1e-3, relu), NHWC input."""
  k = jnp.asarray(w[f'{name}.conv.weight']).transpose(2, 3, 1, 0)   # OIHW -> HWIO
  if isinstance(padding, tuple):
    padding = [(p, p) for p in padding]
  y = jax.lax.conv_general_dilated(x, k, (stride, stride), padding,
                                   dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  g, b = w[f'{name}.bn.weight'], w[f'{name}.bn.bias']
  mean, var = w[f'{name}.bn.running_mean'], w[f'{name}.bn.running_var']
  y = (y - mean) / jnp.sqrt(var + 1e-3) * g + b
  return jax.nn.relu(y)


def _max_pool(x, k=3, s=2):
  return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, k, k, 1), (1, s, s, 1), 'VALID')


def _avg_pool3(x):
  # count_include_pad=True as torchvision's F.avg_pool2d(kernel 3, stride 1, padding 1)
  s = jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), ((0, 0), (1, 1), (1, 1), (0, 0)))
  return s / 9.0


def inception_v3_features(w: dict, images):
  """Inception-v3 (torchvision layout) pool features: u8 [B, H, W, 3] -> f32 [B, 2048].

  Images are resized bilinearly to 299 x 299 and normalised as torchvision's transform_input does.
  """
  c = lambda name, x, **kw: _basic_conv(w, name, x, **kw)
  x = jax.image.resize(images.astype(jnp.float32) / 255.0, (images.shape[0], 299, 299, 3), 'bilinear')
  mean, std = jnp.array([0.485, 0.456, 0.406]), jnp.array([0.229, 0.224, 0.225])
  x = ((x - 0.5) / 0.5 * 0.5 + 0.5 - mean) / std          # transform_input's ImageNet normalisation
  x = c('Conv2d_1a_3x3', x, stride=2)
  x = c('Conv2d_2a_3x3', x)
  x = c('Conv2d_2b_3x3', x, padding=(1, 1))
  x = _max_pool(x)
  x = c('Conv2d_3b_1x1', x)
  x = c('Conv2d_4a_3x3', x)
  x = _max_pool(x)

  def block_a(n, x):
    b1 = c(f'{n}.branch1x1', x)
    b5 = c(f'{n}.branch5x5_2', c(f'{n}.branch5x5_1', x), padding=(2, 2))
    b3 = c(f'{n}.branch3x3dbl_1', x)
    b3 = c(f'{n}.branch3x3dbl_3', c(f'{n}.branch3x3dbl_2', b3, padding=(1, 1)), padding=(1, 1))
    bp = c(f'{n}.branch_pool', _avg_pool3(x))
    return jnp.concatenate([b1, b5, b3, bp], -1)

  def block_b(n, x):
    b3 = c(f'{n}.branch3x3', x, stride=2)
    bd = c(f'{n}.branch3x3dbl_1', x)
    bd = c(f'{n}.branch3x3dbl_3', c(f'{n}.branch3x3dbl_2', bd, padding=(1, 1)), stride=2)
    return jnp.concatenate([b3, bd, _max_pool(x)], -1)

  def block_c(n, x):
    b1 = c(f'{n}.branch1x1', x)
    b7 = c(f'{n}.branch7x7_1', x)
    b7 = c(f'{n}.branch7x7_3', c(f'{n}.branch7x7_2', b7, padding=(0, 3)), padding=(3, 0))
    bd = c(f'{n}.branch7x7dbl_1', x)
    bd = c(f'{n}.branch7x7dbl_2', bd, padding=(3, 0))
    bd = c(f'{n}.branch7x7dbl_3', bd, padding=(0, 3))
    bd = c(f'{n}.branch7x7dbl_4', bd, padding=(3, 0))
    bd = c(f'{n}.branch7x7dbl_5', bd, padding=(0, 3))
    bp = c(f'{n}.branch_pool', _avg_pool3(x))
    return jnp.concatenate([b1, b7, bd, bp], -1)

  def block_d(n, x):
    b3 = c(f'{n}.branch3x3_2', c(f'{n}.branch3x3_1', x), stride=2)
    b7 = c(f'{n}.branch7x7x3_1', x)
    b7 = c(f'{n}.branch7x7x3_2', b7, padding=(0, 3))
    b7 = c(f'{n}.branch7x7x3_3', b7, padding=(3, 0))
    b7 = c(f'{n}.branch7x7x3_4', b7, stride=2)
    return jnp.concatenate([b3, b7, _max_pool(x)], -1)

  def block_e(n, x):
    b1 = c(f'{n}.branch1x1', x)
    b3 = c(f'{n}.branch3x3_1', x)
    b3 = jnp.concatenate([c(f'{n}.branch3x3_2a', b3, padding=(0, 1)),
                          c(f'{n}.branch3x3_2b', b3, padding=(1, 0))], -1)
    bd = c(f'{n}.branch3x3dbl_2', c(f'{n}.branch3x3dbl_1', x), padding=(1, 1))
    bd = jnp.concatenate([c(f'{n}.branch3x3dbl_3a', bd, padding=(0, 1)),
                          c(f'{n}.branch3x3dbl_3b', bd, padding=(1, 0))], -1)
    bp = c(f'{n}.branch_pool', _avg_pool3(x))
    return jnp.concatenate([b1, b3, bd, bp], -1)

  for n in ('Mixed_5b', 'Mixed_5c', 'Mixed_5d'):
    x = block_a(n, x)
  x = block_b('Mixed_6a', x)
  for n in ('Mixed_6b', 'Mixed_6c', 'Mixed_6d', 'Mixed_6e'):
    x = block_c(n, x)
  x = block_d('Mixed_7a', x)
  x = block_e('Mixed_7b', x)
  x = block_e('Mixed_7c', x)
  return x.mean(axis=(1, 2))


def make_inception_feature_fn(path: str, view: int = 0, batch_size: int = 16):
  """images u8 [N, V, H, W, 3] -> f64 [N, 2048], Inception-v3 on one view (index `view`)."""
  w = {k: jnp.asarray(v) for k, v in load_inception_npz(path).items()}
  apply = jax.jit(lambda im: inception_v3_features(w, im))

  def features(images):
    images = np.asarray(images)
    return batched_apply(apply, [images[:, view]], batch_size).astype(np.float64)

  return features


def feature_fn_and_name(feature_params: Any = None, net: FeatureNet | None = None,
                        inception_path: str | None = None):
  """(feature fn, name for tables): Inception when a weights path is given, else the benchmark net."""
  if inception_path:
    return make_inception_feature_fn(inception_path), INCEPTION_NAME
  if feature_params is None or net is None:
    raise ValueError('need the benchmark-trained feature net (train it with '
                     'python -m experiments.train_metric_nets) or an Inception-v3 weights file')
  return make_feature_fn(net, feature_params), FEATURE_NAME
