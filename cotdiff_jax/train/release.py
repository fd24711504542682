"""Parameters-only releases (experiments.export) and their loader.

<out>/params.npz     one array per leaf, key = '/'-joined tree path; bf16 leaves stored as their uint16
                     bit pattern (numpy has no bfloat16), listed in manifest['bf16_leaves']
<out>/manifest.json  format, stage, which ('ema' | 'params'), dtype, config (train config), model_config,
                     env_config, env_hash, command (training), steps, commit (training and export),
                     params_file, sha256 of params.npz, num_params
"""
from __future__ import annotations

import hashlib
import json
import os

from collections.abc import Mapping

import ml_dtypes
import numpy as np

from cotdiff_jax.train import checkpoint

FORMAT = 'cotdiff_jax.release'
PARAMS_FILE, MANIFEST = 'params.npz', 'manifest.json'


def flatten_params(tree, prefix=''):
  """Nested parameter dicts -> {'a/b/c': array} (the npz layout of releases and frozen metric nets)."""
  if isinstance(tree, Mapping):
    out = {}
    for k, v in tree.items():
      out.update(flatten_params(v, f'{prefix}{k}/'))
    return out
  return {prefix[:-1]: np.asarray(tree)}


def unflatten_params(flat: dict) -> dict:
  """Inverse of flatten_params."""
  out: dict = {}
  for path, v in flat.items():
    node = out
    *parents, leaf = path.split('/')
    for p in parents:
      node = node.setdefault(p, {})
    node[leaf] = v
  return out


def sha256_file(path: str) -> str:
  h = hashlib.sha256()
  with open(path, 'rb') as f:
    for chunk in iter(lambda: f.read(1 << 20), b''):
      h.update(chunk)
  return h.hexdigest()


# Manifest key -> the checkpoint metadata key it copies (export writes them, evaluation reads them back).
MANIFEST_FROM_META = {
    'stage': 'stage', 'config': 'train_config', 'model_config': 'model_config', 'env_config': 'env_config',
    'env_hash': 'env_config_hash', 'command': 'command', 'steps': 'step', 'commit': 'git_commit',
    'policy_head': 'policy_head', 'global_batch': 'global_batch', 'tasks': 'tasks', 'saved_at': 'saved_at',
    'devices': 'devices', 'steps_before': 'steps_before', 'examples_before': 'examples_before',
    'init_from': 'init_from', 'software': 'software', 'stage1_ckpt': 'stage1_ckpt',
    'stage1_over_init_from': 'stage1_over_init_from',
    'init_from_benchmark_version': 'init_from_benchmark_version', 'init_from_grown': 'init_from_grown',
    'init_from_variant': 'init_from_variant'}


def examples_seen_by(meta: dict) -> int | None:
  """Training examples behind a checkpoint's or release's weights, counting those of the weights it was
  continued from; None where a continued run's earlier batches were not recorded."""
  step, batch = meta.get('step'), meta.get('global_batch')
  if step is None or batch is None:
    return None
  before = meta.get('examples_before')
  if before is None and meta.get('steps_before'):
    return None
  return int(before or 0) + int(step) * int(batch)


def export(ckpt_dir: str, out_dir: str, dtype: str = 'bfloat16', which: str = 'ema',
           step: int | None = None) -> dict:
  """Writes the release; returns its manifest."""
  if dtype not in ('bfloat16', 'float32'):
    raise ValueError(f"dtype must be 'bfloat16' or 'float32', got {dtype!r}")
  params, meta = checkpoint.load_params(ckpt_dir, which=which, step=step)
  flat = flatten_params(params)
  floats = {k for k, v in flat.items() if np.issubdtype(v.dtype, np.floating)}
  written = write_params(flat, out_dir, floats if dtype == 'bfloat16' else set())
  manifest = {m: meta.get(k) for m, k in MANIFEST_FROM_META.items()}
  manifest.update(
      format=FORMAT, format_version=1, which=which, dtype=dtype,
      export_commit=checkpoint.git_commit(), checkpoint=os.path.abspath(ckpt_dir),
      params_file=PARAMS_FILE, **written)
  write_manifest(manifest, out_dir)
  return manifest


def write_params(flat: dict, out_dir: str, bf16_leaves: set) -> dict:
  """params.npz of a flat {path: array} tree, atomically (a reader never sees half a file); float leaves
  as float32, those named in bf16_leaves as bfloat16 bit patterns. -> the manifest's sha256, bf16_leaves
  and num_params."""
  arrays, as_bf16 = {}, []
  for k, v in flat.items():
    v = np.asarray(v)
    if np.issubdtype(v.dtype, np.floating):
      v = v.astype(np.float32)
      if k in bf16_leaves:
        v = v.astype(ml_dtypes.bfloat16).view(np.uint16)
        as_bf16.append(k)
    arrays[k] = v
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, PARAMS_FILE)
  tmp = os.path.join(out_dir, '.tmp_' + PARAMS_FILE)
  with open(tmp, 'wb') as f:
    np.savez(f, **arrays)
  os.replace(tmp, path)
  return dict(sha256=sha256_file(path), bf16_leaves=sorted(as_bf16),
              num_params=int(sum(a.size for a in arrays.values())))


def write_manifest(manifest: dict, out_dir: str) -> None:
  tmp = os.path.join(out_dir, '.tmp_' + MANIFEST)
  with open(tmp, 'w') as f:
    json.dump(manifest, f, indent=1, sort_keys=True)
  os.replace(tmp, os.path.join(out_dir, MANIFEST))


def is_release(path: str) -> bool:
  return os.path.isfile(os.path.join(path, MANIFEST))


def meta_of_manifest(manifest: dict) -> dict:
  """A release manifest in the shape of a checkpoint's metadata (what evaluation reads)."""
  meta = {k: manifest.get(m) for m, k in MANIFEST_FROM_META.items()}
  return dict(meta, release_sha256=manifest.get('sha256'), release_dtype=manifest.get('dtype'))


def load_release(out_dir: str, as_float32: bool = True):
  """(params, manifest); refuses a params file whose sha256 differs from the manifest's."""
  with open(os.path.join(out_dir, MANIFEST)) as f:
    manifest = json.load(f)
  if manifest.get('format') != FORMAT:
    raise ValueError(f'{out_dir}: not a {FORMAT} release')
  path = os.path.join(out_dir, manifest['params_file'])
  digest = sha256_file(path)
  if digest != manifest['sha256']:
    raise ValueError(f'{path}: sha256 {digest} != manifest {manifest["sha256"]} (corrupt or replaced)')
  bf16 = set(manifest.get('bf16_leaves', ()))
  flat = {}
  with np.load(path, allow_pickle=False) as z:
    for k in z.files:
      v = z[k]
      if k in bf16:
        v = v.view(ml_dtypes.bfloat16)
        if as_float32:
          v = v.astype(np.float32)
      flat[k] = v
  return unflatten_params(flat), manifest


def load_weights(directory: str, which: str = 'ema'):
  """(params as numpy, metadata) from a checkpoint dir or a release dir (evaluation, init_from)."""
  if is_release(directory):
    params, manifest = load_release(directory)
    if manifest.get('which') != which:
      print(f'note: release {directory} holds {manifest.get("which")!r} weights (asked for {which!r})')
    return params, meta_of_manifest(manifest)
  return checkpoint.load_params(directory, which)
