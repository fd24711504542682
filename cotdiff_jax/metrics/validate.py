"""Train, validate and freeze the benchmark-trained metric nets (feature net, probe, contrastive model).

No metric net is used before it passes its checks on held-out ground-truth keyframes:
* probe: fraction of visible objects decoded within tol of their true position >= min_accuracy;
* features: FID between two random halves of held-out keyframes is near 0 and far below the FID of
  the same half against noised or block-shuffled copies of the other half;
* contrastive model: prompt -> final-keyframe retrieval beats chance and the final keyframe outscores
  x_0 for most episodes.
Then each net is frozen: params saved as `<dir>/<name>.npz` (one array per '/'-joined param path) and
`<dir>/<name>.json` (config, sha256 checksum of the params, validation numbers, env config hash);
`load_frozen` refuses a file whose checksum does not match. Every results table records the checksums.
"""
from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cotdiff_jax.metrics import fid as fidlib
from cotdiff_jax.metrics import features as featlib
from cotdiff_jax.metrics import instruction as instrlib
from cotdiff_jax.metrics import probe as probelib
from cotdiff_jax.train import release

NET_NAMES = ('features', 'probe', 'contrastive')
FORMAT = 'cotdiff_jax.metric_net'


# ------------------------------------------------------------------------------------------ freezing

def params_checksum(params) -> str:
  """sha256 over every parameter's path, dtype, shape and bytes, in sorted path order."""
  h = hashlib.sha256()
  for key, arr in sorted(release.flatten_params(params).items()):
    a = np.ascontiguousarray(arr)
    h.update(f'{key}|{a.dtype.str}|{a.shape}|'.encode())
    h.update(a.tobytes())
  return h.hexdigest()


def save_frozen(directory: str, name: str, params, meta: dict) -> str:
  """Write <name>.npz and <name>.json; returns the checksum."""
  os.makedirs(directory, exist_ok=True)
  checksum = params_checksum(params)
  flat = release.flatten_params(params)
  tmp = os.path.join(directory, f'.{name}.tmp.npz')
  np.savez(tmp, **flat)
  os.replace(tmp, os.path.join(directory, f'{name}.npz'))
  record = dict(format=FORMAT, name=name, sha256=checksum, **meta)
  with open(os.path.join(directory, f'{name}.json'), 'w') as f:
    json.dump(record, f, indent=1, default=_json_default)
  return checksum


def load_frozen(directory: str, name: str, require_passed: bool = True) -> tuple[dict, dict]:
  """(params, meta); raises if files are missing, the checksum differs or (unless require_passed is
  False: kept only to sit beside retrained nets, never used) the net failed validation."""
  npz, js = os.path.join(directory, f'{name}.npz'), os.path.join(directory, f'{name}.json')
  if not (os.path.isfile(npz) and os.path.isfile(js)):
    raise FileNotFoundError(f'metric net {name!r} not found in {directory!r}: train it with '
                            'python -m experiments.train_metric_nets')
  with open(js) as f:
    meta = json.load(f)
  if meta.get('format') != FORMAT:
    raise ValueError(f'{js}: format {meta.get("format")!r} is not {FORMAT!r}')
  with np.load(npz, allow_pickle=False) as z:
    params = release.unflatten_params({k: np.asarray(z[k]) for k in z.files})
  got = params_checksum(params)
  if got != meta['sha256']:
    raise ValueError(f'{npz}: params checksum {got[:12]} != recorded {meta["sha256"][:12]}: '
                     'the file changed after freezing')
  if require_passed and not meta.get('validation', {}).get('passed', False):
    raise ValueError(f'metric net {name!r} in {directory!r} did not pass validation: '
                     f'{meta.get("validation")}')
  return params, meta


def _json_default(x):
  if isinstance(x, (np.generic,)):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  return repr(x)


# ------------------------------------------------------------------------------------------- training

def fit(loss_fn: Callable, params, table: dict, steps: int, batch_size: int, lr: float = 1e-3,
        seed: int = 0, log_every: int = 0, name: str = '') -> tuple[Any, list[dict]]:
  """Adam with warmup-cosine on random batches of `table` rows; loss_fn(params, batch) -> (loss, aux)."""
  sched = optax.warmup_cosine_decay_schedule(0.0, lr, max(1, steps // 20), max(steps, 2), lr * 0.05)
  opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=1e-4))
  opt_state = opt.init(params)

  @jax.jit
  def update(params, opt_state, batch):
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
    upd, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, upd), opt_state, aux

  n = next(iter(table.values())).shape[0]
  rng = np.random.default_rng(seed)
  history = []
  for step in range(steps):
    idx = rng.choice(n, batch_size, replace=n < batch_size)
    batch = {k: jnp.asarray(v[idx]) for k, v in table.items()}
    params, opt_state, aux = update(params, opt_state, batch)
    if log_every and (step % log_every == 0 or step == steps - 1):
      rec = {k: float(v) for k, v in aux.items()}
      rec['step'] = step
      history.append(rec)
      print(f'[{name}] step {step}: ' + ' '.join(f'{k}={v:.4g}' for k, v in rec.items() if k != 'step'),
            flush=True)
  return params, history


def feature_rows(table: dict) -> dict:
  return {k: table[k] for k in ('images', 'ids', 'shape', 'texture', 'active')}


def probe_rows(table: dict) -> dict:
  return {k: table[k] for k in ('images', 'ids', 'shape', 'texture', 'pickable')}


# ----------------------------------------------------------------------------------------- validation

def shuffle_blocks(images: np.ndarray, block: int | None = None, seed: int = 0) -> np.ndarray:
  """Permute the block x block tiles of every view of every image: same colours, wrong layout."""
  x = np.asarray(images)
  *lead, h, w, c = x.shape
  block = block or max(2, h // 8)      # about an object's size at the default 0.5 m / 64 rows
  hb, wb = h // block, w // block
  tiles = x.reshape(-1, hb, block, wb, block, c).transpose(0, 1, 3, 2, 4, 5).reshape(-1, hb * wb, block, block, c)
  rng = np.random.default_rng(seed)
  out = np.stack([t[rng.permutation(hb * wb)] for t in tiles])
  return out.reshape(-1, hb, wb, block, block, c).transpose(0, 1, 3, 2, 4, 5).reshape(x.shape)


def add_noise(images: np.ndarray, sigma: float = 40.0, seed: int = 0) -> np.ndarray:
  rng = np.random.default_rng(seed)
  return np.clip(np.asarray(images, np.float32) + rng.normal(0, sigma, images.shape), 0, 255).astype(np.uint8)


def validate_features(feature_fn, images: np.ndarray, seed: int = 0, max_ratio: float = 0.25) -> dict:
  """FID / KID of half A against half B, noised B and block-shuffled B (held-out keyframes)."""
  rng = np.random.default_rng(seed)
  perm = rng.permutation(images.shape[0])
  half = images.shape[0] // 2
  a, b = images[perm[:half]], images[perm[half:2 * half]]
  fa = feature_fn(a)
  out = {'n_per_half': int(half)}
  import warnings
  for label, other in (('halves', b), ('noised', add_noise(b, seed=seed)), ('shuffled', shuffle_blocks(b, seed=seed))):
    fo = feature_fn(other)
    with warnings.catch_warnings():
      warnings.simplefilter('ignore')
      out[f'fid_{label}'] = fidlib.fid_from_features(fa, fo)[0]
    out[f'kid_{label}'] = fidlib.kid_from_features(fa, fo, num_subsets=20, subset_size=min(half, 200))[0]
  worst = min(out['fid_noised'], out['fid_shuffled'])
  out['ratio'] = out['fid_halves'] / max(worst, 1e-12)
  out['max_ratio'] = max_ratio
  # FID's finite-sample bias grows like d / n: with fewer than 4 d samples per half even identical
  # distributions show a large FID, so the check falls back to KID (unbiased) and says so.
  out['feature_dim'] = int(fa.shape[1])
  out['fid_reliable'] = bool(half >= 4 * fa.shape[1])
  kid_ok = out['kid_halves'] < max_ratio * min(out['kid_noised'], out['kid_shuffled'])
  fid_ok = out['ratio'] < max_ratio
  out['passed'] = bool(kid_ok and (fid_ok or not out['fid_reliable']))
  return out


def validate_probe(decode_fn, table: dict, tol: float = probelib.DEFAULT_TOL,
                   min_accuracy: float = 0.9, top_index: int = 0) -> dict:
  """Decoding accuracy on held-out ground-truth keyframes (visible active pickables only)."""
  q = featlib.MAX_PICKABLE
  visible = np.stack([np.any(table['ids'][:, top_index] == k + 1, axis=(1, 2)) for k in range(q)], 1)
  valid = visible & table['pickable']
  res = probelib.state_grounded_score(decode_fn, table['images'], table['shape'], table['texture'],
                                      table['pos'], valid, tol)
  res.pop('matched')
  out = dict(object_accuracy=res['object_accuracy'], keyframe_accuracy=res['score'],
             mean_error_m=res['mean_error'], tol_m=tol, objects=int(valid.sum()), keyframes=res['n'],
             min_accuracy=min_accuracy)
  out['passed'] = bool(out['object_accuracy'] >= min_accuracy)
  return out


def validate_contrastive(embed_fns, pairs: dict, min_final_over_first: float = 0.8,
                         chance_factor: float = 2.0) -> dict:
  """Retrieval prompt -> final keyframe among held-out episodes, and score(final) > score(x_0).

  embed_fns = instruction.make_embed_fns(...); scores are max(cos, 0) as in instruction.py."""
  embed_images, embed_prompts = embed_fns
  e = pairs['final'].shape[0]
  p = embed_prompts(*[pairs[k] for k in ('prompt_tokens', 'prompt_img_ref', 'prompt_mask',
                                         'bank_images', 'bank_mask')])
  sim = np.maximum(p @ embed_images(pairs['final']).T, 0.0)           # prompt i vs final j
  s_first = np.maximum(np.sum(p * embed_images(pairs['first']), -1), 0.0)
  s_final = np.diag(sim)
  top1 = float(np.mean(np.argmax(sim, 1) == np.arange(e)))
  order = float(np.mean(s_final > s_first))
  out = dict(episodes=int(e), retrieval_top1=top1, chance=1.0 / e, final_over_first=order,
             mean_final_score=float(s_final.mean()), mean_first_score=float(s_first.mean()),
             min_final_over_first=min_final_over_first)
  out['passed'] = bool(top1 >= chance_factor / e and order >= min_final_over_first and s_final.mean() > 0)
  return out


# ----------------------------------------------------------------------------------------- the bundle

def build_nets(spec: dict):
  """Flax modules from saved net configs (the 'config' entry of each frozen net's JSON), one per name in spec."""
  make = {
      'features': lambda c: featlib.FeatureNet(tuple(c['widths']), c['feature_dim']),
      'probe': lambda c: probelib.PositionProbe(c['width']),
      'contrastive': lambda c: instrlib.PromptImageModel(c['vocab_size'], tuple(c['widths']), c['dim'],
                                                         c.get('max_images', 6)),
  }
  return {name: make[name](c) for name, c in spec.items()}


def load_feature_fn(directory: str, image_shape: tuple | None = None):
  """Only the frozen feature net (FID / KID need nothing else) -> (feature_fn, name, sha256).
  image_shape (views, height, width) of the images it will see: refused when the net was trained on others."""
  params, meta = load_frozen(directory, 'features')
  e = meta.get('env_config') or {}
  if image_shape is not None and e:
    trained = (len(e['views']), e['height'], e['width'])
    if tuple(image_shape) != trained:
      raise ValueError(f'feature net in {directory!r} was trained on (views, height, width) {trained}, the '
                       f'images here are {tuple(image_shape)}: train one at this size (experiments.train_metric_nets '
                       '--height/--width)')
  c = meta['config']
  net = featlib.FeatureNet(tuple(c['widths']), c['feature_dim'])
  return featlib.make_feature_fn(net, params), featlib.FEATURE_NAME, meta['sha256']


NET_USES = {'features': 'FID / KID', 'probe': 'state-grounded score and reach error',
            'contrastive': 'instruction following (Fig. 5)'}


def load_metric_nets(directory: str, partial: bool = False) -> dict:
  """Frozen nets -> dict(feature_fn, decode_fn, score_fn, names, checksums, meta, unavailable); each checked.

  By default all three must load (exist, passed validation, checksum intact) or this raises. With
  partial=True a net that cannot load is left out, its function is None and unavailable[name] says
  why, so a report can give the metrics the validated nets support; raises if none loads."""
  out = {'checksums': {}, 'meta': {}, 'unavailable': {}}
  params = {}
  for name in NET_NAMES:
    try:
      params[name], meta = load_frozen(directory, name)
    except (FileNotFoundError, ValueError) as e:
      if not partial:
        raise
      out['unavailable'][name] = str(e)
      continue
    out['checksums'][name] = meta['sha256']
    out['meta'][name] = meta
  if not params:
    raise ValueError(f'no metric net in {directory!r} loads: ' + '; '.join(out['unavailable'].values()))
  hashes = {out['meta'][n].get('env_config_hash') for n in params}
  if len(hashes) > 1:
    raise ValueError(f'metric nets in {directory!r} come from different env configs {sorted(map(str, hashes))}')
  nets = build_nets({name: out['meta'][name]['config'] for name in params})
  out['feature_fn'] = featlib.make_feature_fn(nets['features'], params['features']) if 'features' in nets else None
  out['decode_fn'] = (probelib.make_decode_fn(nets['probe'], params['probe'],
                                              out['meta']['probe']['config'].get('top_index', 0))
                      if 'probe' in nets else None)
  out['score_fn'] = instrlib.make_score_fn(nets['contrastive'], params['contrastive']) if 'contrastive' in nets else None
  out['names'] = {'features': featlib.FEATURE_NAME, 'probe': probelib.PROBE_NAME,
                  'contrastive': instrlib.CONTRASTIVE_NAME}
  return out
