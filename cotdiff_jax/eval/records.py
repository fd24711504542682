"""Per-episode evaluation records: one NPZ of arrays plus one JSON of readable facts per
(method, task, level, seed). No pickle anywhere (np.load(allow_pickle=False) reads it back).

    <dir>/<name>.npz    arrays with a leading episode axis (docs/evaluation.md lists every field)
    <dir>/<name>.json   {"format": FORMAT, "meta": {...}, "episodes": [{index, prompt, success,
                        failure, failure_reason, steps, clipped_actions, refused_actions, retried_actions,
                        reach_error_mean}, ...], "failures": {reason: count}}
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from envs.tabletop import prompts
from envs.tabletop.tasks import base

FORMAT = 'cotdiff_jax.eval.records/1'


def record_name(method: str, task: str, level: str, seed: int) -> str:
  return f'{method}_{task}_{level}_s{seed}'


def failure_name(code: int) -> str:
  return base.FAILURES[int(code)] if 0 <= int(code) < len(base.FAILURES) else f'unknown_{int(code)}'


def tally_failures(failure_codes, success=None) -> dict:
  """{reason: count} over episodes that did not succeed (success episodes have code 0)."""
  codes = np.asarray(failure_codes).reshape(-1)
  ok = np.zeros_like(codes, bool) if success is None else np.asarray(success).reshape(-1)
  out = {}
  for c in codes[~ok]:
    name = failure_name(c) if c else 'none'
    out[name] = out.get(name, 0) + 1
  return dict(sorted(out.items()))


def _finite_or_none(x):
  x = float(x)
  return x if math.isfinite(x) else None


def episode_summaries(arrays: dict) -> list[dict]:
  n = int(arrays['success'].shape[0])
  out = []
  for i in range(n):
    reach = arrays['reach_error'][i][arrays['valid'][i]]
    reach = reach[np.isfinite(reach)]
    out.append({
        'index': int(arrays['episode_index'][i]) if 'episode_index' in arrays else i,
        'prompt': prompts.to_string(arrays['prompt_tokens'][i], arrays['prompt_img_ref'][i],
                                    arrays['prompt_mask'][i]),
        'success': bool(arrays['success'][i]),
        'failure': int(arrays['failure'][i]),
        'failure_reason': failure_name(arrays['failure'][i]),
        'steps': int(arrays['steps'][i]),
        'clipped_actions': int(arrays['clipped'][i].sum()),
        'refused_actions': int(arrays['refused'][i].sum()),
        'retried_actions': int(arrays['retried'][i].sum()) if 'retried' in arrays else 0,
        'reach_error_mean': _finite_or_none(reach.mean()) if reach.size else None,
        **({'milestones': [int(arrays['milestones'][i].max()), int(arrays['milestones_total'][i])]}
           if 'milestones' in arrays else {}),
        **({'subprompts': [prompts.to_string(arrays['subprompt_tokens'][i, t], arrays['subprompt_img_ref'][i, t],
                                             arrays['subprompt_mask'][i, t])
                           for t in np.flatnonzero(arrays['valid'][i])]}
           if 'subprompt_tokens' in arrays else {}),
    })
  return out


def save_records(directory: str, name: str, arrays: dict, meta: dict) -> tuple[str, str]:
  """Writes <name>.npz (compressed) and <name>.json; returns both paths."""
  os.makedirs(directory, exist_ok=True)
  npz = os.path.join(directory, name + '.npz')
  js = os.path.join(directory, name + '.json')
  clean = {k: np.asarray(v) for k, v in arrays.items()}
  for k, v in clean.items():
    if v.dtype == object:
      raise TypeError(f'record field {k!r} has dtype object (would need pickle)')
  np.savez_compressed(npz, **clean)
  doc = {'format': FORMAT, 'meta': meta, 'episodes': episode_summaries(clean),
         'failures': tally_failures(clean['failure'], clean['success'])}
  with open(js, 'w') as f:
    json.dump(doc, f, indent=1, sort_keys=True, allow_nan=False)
  return npz, js


def load_records(directory: str, name: str) -> tuple[dict, dict]:
  """(arrays, json document) as written by save_records."""
  with np.load(os.path.join(directory, name + '.npz'), allow_pickle=False) as z:
    arrays = {k: z[k] for k in z.files}
  with open(os.path.join(directory, name + '.json')) as f:
    doc = json.load(f)
  if doc.get('format') != FORMAT:
    raise ValueError(f'{name}: record format {doc.get("format")!r}, expected {FORMAT!r}')
  return arrays, doc
