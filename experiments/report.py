"""docs/results.md and its figures from saved evaluations.

  python -m experiments.report --evals runs/eval --records runs/eval/records [--metric_nets runs/metric_nets]
      [--out docs/results.md] [--fig_dir docs/img/results]
  python -m experiments.report --loss_curves runs/gpu --loss_png docs/img/training/gpu_h100_losses.png

--evals: a directory of experiments.evaluate --json files (or a comma list of files); --records: the
per-episode records (docs/evaluation.md). With --metric_nets (the frozen, validated nets of
experiments.train_metric_nets) the report adds FID / KID of generated subgoals against the oracle's
keyframes, the state-grounded score and the per-step instruction-following curve (Fig. 5); each of
those tables names the feature net / model and records its sha256. Ground truth for a method's
episodes = the oracle_subgoal records of the same task, level and eval seed (same episodes).

An existing --out file keeps everything above the line GENERATED_MARKER (hand-written notes); the
part below it is regenerated. A file without that line is refused unless --overwrite is given.

Figures are drawn with numpy and written with envs.tabletop.render.write_png (no plotting library).
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys

import numpy as np

from envs.tabletop import version

# The paper's Table 1 (L1 success, %), quoted only as the paper's numbers.
PAPER_TABLE1 = {
    'CoTDiffusion (paper)': {'rearrange': 59.0, 'reasoning': 51.7, 'constraints': 83.1, 'overall': 64.6},
    'VIMA (paper)': {'rearrange': 43.1, 'reasoning': 38.2, 'constraints': 67.2, 'overall': 49.5},
}
FAMILY_COLS = ('rearrange', 'reasoning', 'constraints', 'overall')
LEVELS = ('L1', 'L2', 'L3-object', 'L3-combo')
PALETTE = np.array([(40, 80, 200), (200, 40, 40), (40, 160, 60), (240, 130, 30), (130, 50, 170),
                    (40, 190, 200), (120, 75, 35), (30, 30, 30)], np.uint8)


# ---------------------------------------------------------------------------------------- loading

def load_evals(spec: str) -> list[dict]:
  files = sorted(glob.glob(os.path.join(spec, '*.json'))) if os.path.isdir(spec) else spec.split(',')
  out = []
  for f in files:
    with open(f) as fh:
      doc = json.load(fh)
    if 'summary' in doc and 'method' in doc:       # skip sweeps and other JSON
      doc['_file'] = f
      out.append(doc)
  return out


def load_record_set(directory: str) -> dict:
  """{(method, task, level, seed): (arrays, doc)} of every record in directory."""
  from cotdiff_jax.eval import records
  out = {}
  for js in sorted(glob.glob(os.path.join(directory, '*.json'))):
    name = os.path.basename(js)[:-5]
    if not os.path.isfile(os.path.join(directory, name + '.npz')):
      continue
    arrays, doc = records.load_records(directory, name)
    m = doc['meta']
    out[(m['method'], m['task'], m['level'], int(m['seed']))] = (arrays, doc)
  return out


# ----------------------------------------------------------------------------------------- tables

def _pct(b: dict | None) -> str:
  if not b:
    return 'n/a'
  std = b.get('std')
  s = f"{100 * b['mean']:.1f}"
  if std is not None and np.isfinite(std):
    s += f' ± {100 * std:.1f}'
  return s


def benchmark_of(e: dict) -> str:
  """The benchmark version an evaluation ran on: its own record, else the one its weights' env hash
  identifies (JSONs older than the field), else '?'."""
  if e.get('benchmark_version'):
    return e['benchmark_version']
  found = {version.ENV_HASH_VERSIONS.get(m.get('env_config_hash')) for m in (e.get('models') or {}).values()}
  return f'{found.pop()} (env hash)' if len(found) == 1 and None not in found else '?'


def _version_sort_key(v) -> tuple:
  """Newest benchmark version first; unrecorded versions last."""
  try:
    return tuple(-x for x in version.parse(str(v).split(' ')[0]))   # '0.2.0 (env hash)' -> 0.2.0
  except ValueError:
    return (1,)


def method_label(e: dict) -> str:
  """The row's method as tables and figures name it. A SuSIE method run on a folder without a
  SuSIE-trained stage evaluates the CoTDiffusion planner with S's inputs dropped (evaluate's fallback):
  an inference-time ablation, which must not read as the paper's SuSIE row."""
  from cotdiff_jax import planner as planner_lib
  planner = (e.get('models') or {}).get('planner') or {}
  if e['method'] in planner_lib.PLANNER_STAGE and planner.get('stage') == 'diffusion':
    return f"cotdiff-noS ({e['method']} method on the CoTDiffusion planner)"
  return e['method']


def success_table(evals: list[dict], level: str) -> str:
  rows = [e for e in evals if e.get('level') == level]
  if not rows:
    return ''
  head = ('| method | benchmark | views | ' + ' | '.join(FAMILY_COLS) + ' | Wilson 95% (overall) | episodes | seeds '
          '| params | train steps | clipped | reach err (m) |')
  lines = [head, '|' + '---|' * (head.count('|') - 1)]
  # Rows that would read alike (one method, both per-family or not, one benchmark: a wider baseline, an
  # ablation) are told apart by their file's name.
  name = lambda e: f"{method_label(e)}{' (per-family models)' if e.get('per_family') else ''}"
  same = collections.Counter((name(e), benchmark_of(e)) for e in rows)
  # Rows of one method on two benchmark versions are different rows (episodes differ), newest first.
  for e in sorted(rows, key=lambda e: (e['method'], _version_sort_key(benchmark_of(e)))):
    fam = e['summary']['families']
    ov = fam.get('overall', {})
    models = e.get('models', {})
    # evaluate.py's provenance: per tree 'params', 'step', 'source' ('fresh' = untrained weights)
    params = sum(int(m.get('params', 0) or 0) for m in models.values())
    # total_steps: a continued run (train config init_from) counts the steps of the weights it began from
    steps = ', '.join(f"{w}: {m.get('total_steps') or m.get('step', 'fresh' if m.get('source') == 'fresh' else '?')}"
                      for w, m in models.items()) or 'n/a'
    reach = ov.get('reach_error')
    label = name(e)
    if same[(label, benchmark_of(e))] > 1 and e.get('_file'):
      label += f": {os.path.splitext(os.path.basename(e['_file']))[0]}"
    lines.append(
        f"| {label} | {benchmark_of(e)} | {','.join(e.get('views', []))} | "
        + ' | '.join(_pct(fam.get(f)) for f in FAMILY_COLS)
        + f" | [{100 * ov.get('wilson_low', 0):.1f}, {100 * ov.get('wilson_high', 1):.1f}]"
        f" | {ov.get('episodes', '?')} | {','.join(map(str, e.get('eval_seeds', [])))}"
        f" | {params or 'n/a'} | {steps} | {_fmt_float(ov.get('clipped_fraction'))}"
        f" | {_fmt_float(reach)} |")
  if level == 'L1':
    for name, vals in PAPER_TABLE1.items():
      lines.append(f'| {name} | - | - | ' + ' | '.join(f'{vals[f]:.1f}' for f in FAMILY_COLS)
                   + ' | - | - | - | - | - | - | - |')
  return '\n'.join(lines)


def _fmt_float(x, digits=3) -> str:
  return 'n/a' if x is None or (isinstance(x, float) and not np.isfinite(x)) else f'{x:.{digits}f}'


# ------------------------------------------------------------------------------ metric-net sections

def _gt_for(recs: dict, method: str, task: str, level: str, seed: int):
  gt = recs.get(('oracle_subgoal', task, level, seed))
  if gt is None:
    return None
  arrays, _ = recs[(method, task, level, seed)]
  if not np.array_equal(gt[0]['episode_index'], arrays['episode_index']):
    return None
  return gt[0]


def image_metrics(recs: dict, nets: dict) -> tuple[list[dict], dict]:
  """Per (method, family, level): FID / KID of subgoals against the oracle's, the state-grounded score;
  and per method and level the per-step normalized instruction-following curve (levels are never pooled:
  an L3 episode's subgoals are not L1's)."""
  from cotdiff_jax.metrics import fid as fidlib, instruction as instrlib
  from envs.tabletop import config as envcfg
  gen, ref, ground, curves = {}, {}, {}, {}
  gt_done = set()
  for (method, task, level, seed), (a, _) in recs.items():
    if method in ('oracle_subgoal', 'abstract') or 'subgoals' not in a:
      continue
    gt = _gt_for(recs, method, task, level, seed)
    if gt is None:
      continue
    grp = (envcfg.FAMILY_OF_TASK[task], level)
    if (task, level, seed) not in gt_done:
      # The same scores of the oracle's own keyframes: the probe's and the contrastive model's ceiling
      # on these episodes, without which a planner's numbers cannot be read.
      gt_done.add((task, level, seed))
      _score_chain(GT_ROW, grp, gt, gt, nets, ground, curves, task)
    _score_chain(method, grp, a, gt, nets, ground, curves, task)
    v = a['valid'].astype(bool)
    key = (method, grp)
    gen.setdefault(key, []).append(a['subgoals'][v])
    ref.setdefault(key, []).append(gt['subgoals'][gt['valid'].astype(bool)])
  rows = []
  no_fid = dict(fid=float('nan'), n_generated=0, n_reference=0, kid=float('nan'), kid_std=float('nan'), kid_subset=0)
  for key in sorted(gen):
    g, r = np.concatenate(gen[key]), np.concatenate(ref[key])
    if min(len(g), len(r)) < 4:
      continue
    f = (fidlib.fid_and_kid(nets['feature_fn'](g), nets['feature_fn'](r)) if nets.get('feature_fn') is not None
         else dict(no_fid, n_generated=len(g), n_reference=len(r)))
    m, o = _pooled(ground.get(key, []))
    rows.append(dict(method=key[0], family=key[1][0], level=key[1][1], fid=f['fid'], n_gen=f['n_generated'], n_ref=f['n_reference'],
                     kid=f['kid'], kid_std=f['kid_std'], kid_subset=f['kid_subset'],
                     **_grounded_fields(m, o)))
  for (method, (fam, level)), parts in sorted(ground.items()):
    if method == GT_ROW:
      rows.append(dict(method=GT_ROW, family=fam, level=level, **_grounded_fields(*_pooled(parts))))
  mean_curves = {}
  for method, parts in curves.items():
    width = max(s.shape[1] for s, _ in parts)
    score = np.concatenate([np.pad(s, ((0, 0), (0, width - s.shape[1])), constant_values=np.nan) for s, _ in parts])
    gt = np.concatenate([g for _, g in parts])
    mean_curves[method] = dict(mean=instrlib.ratio_of_mean_scores(score, gt), count=np.isfinite(score).sum(0))
  return rows, mean_curves


GT_ROW = 'oracle keyframes (reference)'


def _pooled(parts) -> tuple[np.ndarray, np.ndarray]:
  """(subgoal matches, object hits) of _score_chain's (matched, object_hits) pairs, concatenated."""
  if not parts:
    return np.zeros(0, bool), np.zeros(0, bool)
  return np.concatenate([m for m, _ in parts]), np.concatenate([o for _, o in parts])


def _grounded_fields(matched, hits) -> dict:
  mean = lambda a: float(a.mean()) if a.size else float('nan')
  return dict(grounded=mean(matched), grounded_n=int(matched.size), objects=mean(hits), objects_n=int(hits.size))


def on_oracle_path(chain: dict, gt: dict, tol_m: float | None = None) -> np.ndarray:
  """bool [N, T]: before step t, every active pickable of `chain`'s run stood within tol_m (table xy,
  the probe's tolerance by default) of where it stood in the oracle-subgoal run `gt` of the same episode."""
  from cotdiff_jax.metrics import probe as probelib
  tol_m = probelib.DEFAULT_TOL if tol_m is None else tol_m
  t = chain['valid'].shape[1]
  kp = chain['obj_pos'].shape[2]
  dist = np.linalg.norm(chain['obj_pos'][:, :t, :, :2] - gt['obj_pos'][:, :t, :, :2], axis=-1)
  return np.all((dist <= tol_m) | ~chain['active'][:, None, :kp].astype(bool), axis=-1)


def _score_chain(name, grp, chain, gt, nets, ground, curves, task) -> None:
  """State-grounded matches and instruction-following ratios of one record's subgoals (`chain`, which
  also holds the episodes' prompts) against the oracle's positions and final observation in the same
  episodes (`gt`), appended to ground[(name, grp)] and the curve of name (and level)."""
  from cotdiff_jax.metrics import instruction as instrlib, probe as probelib
  from envs.tabletop import config as envcfg
  v = chain['valid'].astype(bool)
  # State-grounded: subgoal t of episode e against the oracle's position after step t, same episode,
  # only where both runs stood in the same state before step t.
  both = v & gt['valid'].astype(bool) & on_oracle_path(chain, gt)
  e_idx, t_idx = np.nonzero(both)
  if e_idx.size and nets.get('decode_fn') is not None:
    kp = gt['obj_pos'].shape[2]
    res = probelib.state_grounded_score(nets['decode_fn'], chain['subgoals'][e_idx, t_idx],
                                        chain['shape'][e_idx], chain['texture'][e_idx],
                                        gt['obj_pos'][e_idx, t_idx + 1], gt['active'][e_idx][:, :kp])
    ground.setdefault((name, grp), []).append((res['matched'], res['object_hits']))
  ok = gt['success'].astype(bool)
  # A task that ends where it started has a final frame like x_0: it cannot normalize the curve.
  if ok.any() and nets.get('score_fn') is not None and task not in envcfg.ENDS_AT_START:
    last = gt['steps'][ok].astype(int)
    final = gt['observations'][ok][np.arange(ok.sum()), last]
    prompt = {k: chain[k][ok] for k in ('prompt_tokens', 'prompt_img_ref', 'prompt_mask', 'bank_images', 'bank_mask')}
    prompt['valid'] = v[ok]
    r = instrlib.normalized_scores(nets['score_fn'], chain['subgoals'][ok], final, prompt)
    curves.setdefault(name if grp[1] == 'L1' else f'{name} {grp[1]}', []).append((r['score'], r['gt_score']))


def fidelity_table(rows: list[dict], nets: dict) -> str:
  from cotdiff_jax.metrics import fid as fidlib
  if not rows:
    return '_No generated subgoals with matching oracle_subgoal records: nothing to compare._'
  lines = ['| method | family | level | FID | KID (± std over subsets) | n generated / n reference | state-grounded score (n) '
           '| objects placed (n) |', '|---|---|---|---|---|---|---|---|']
  no_probe = nets.get('decode_fn') is None
  objects = lambda r: f"{_fmt_float(r['objects'])} ({r['objects_n']})" if not no_probe else 'n/a'
  for r in rows:
    if r['method'] == GT_ROW:   # the probe's own accuracy on the oracle's keyframes; no FID against itself
      lines.append(f"| {r['method']} | {r['family']} | {r['level']} | - | - | - | {_fmt_float(r['grounded'])} "
                   f"({r['grounded_n']}) | {objects(r)} |")
      continue
    if nets.get('feature_fn') is None:
      fid, kid = 'n/a (no validated feature net)', 'n/a'
    else:
      fid = f"{r['fid']:.3f}"
      kid = fidlib.format_kid(r['kid'], r['kid_std'], r['kid_subset'], r['n_gen'], r['n_ref'])
    grounded = 'n/a (no validated probe)' if no_probe else f"{_fmt_float(r['grounded'])} ({r['grounded_n']})"
    lines.append(f"| {r['method']} | {r['family']} | {r['level']} | {fid} | {kid} | {r['n_gen']} / {r['n_ref']} | {grounded} "
                 f"| {objects(r)} |")
  return '\n'.join(lines)


def checksum_lines(nets: dict) -> str:
  lines = [f"- {name}: {nets['names'][name]}, sha256 `{nets['checksums'][name][:16]}`, validation passed"
           for name in ('features', 'probe', 'contrastive') if name in nets['checksums']]
  from cotdiff_jax.metrics import validate as val
  lines += [f"- {name}: {nets['names'][name]}, **not used** (so no {val.NET_USES[name]}): {why}"
            for name, why in nets.get('unavailable', {}).items()]
  return '\n'.join(lines)


# ----------------------------------------------------------------------------------------- figures

def _canvas(h, w):
  return np.full((h, w, 3), 255, np.uint8)


def _axes(img, x0, y0, x1, y1, ticks=5):
  img[y1, x0:x1 + 1] = 0
  img[y0:y1 + 1, x0] = 0
  for i in range(ticks + 1):      # grid lines at 0, 20, ..., 100 %
    y = y1 - round(i * (y1 - y0) / ticks)
    img[y, x0:x1 + 1:4] = 170
    img[y, x0 - 4:x0] = 0


def bar_figure(groups: list[str], series: list[str], values: np.ndarray, h=240, bar=14) -> np.ndarray:
  """values [len(groups), len(series)] in [0, 1] (NaN = missing). Series coloured by PALETTE order."""
  ng, ns = values.shape
  gap = bar * 2
  w = 40 + ng * (ns * bar + gap) + 20
  img = _canvas(h, w)
  x0, y0, y1 = 30, 10, h - 20
  _axes(img, x0, y0, w - 10, y1)
  for g in range(ng):
    for s in range(ns):
      v = values[g, s]
      if not np.isfinite(v):
        continue
      left = x0 + gap // 2 + g * (ns * bar + gap) + s * bar
      top = y1 - int(round(np.clip(v, 0, 1) * (y1 - y0)))
      img[top:y1, left + 1:left + bar - 1] = PALETTE[s % len(PALETTE)]
  return img


def paired_figure(result: dict, span: float = 0.5, w: int = 720, row_h: int = 22) -> np.ndarray:
  """A forest plot of experiments.compare's paired result: per task, then per family, A - B in points
  with its 95% interval, on a fixed axis of +-span (a difference past it is drawn to the edge, with an
  arrow). Bars whose interval excludes 0 are blue (A ahead) or red (B ahead), others grey. Text needs
  cv2 (opencv-python-headless), imported here only."""
  import cv2
  from cotdiff_jax.eval import paired
  a, b = paired.labels(result)
  rows = paired.rows(result)
  top, label_w, right = 44, 250, 20
  h = top + row_h * (len(rows) + 1) + 30
  img = _canvas(h, w)
  x0, x1 = label_w, w - right
  to_x = lambda d: int(round(x0 + (np.clip(d, -span, span) + span) / (2 * span) * (x1 - x0)))
  text = lambda t, x, y, scale=0.42, c=(0, 0, 0): cv2.putText(img, t, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale,
                                                             c, 1, cv2.LINE_AA)
  text(f'{a} - {b}, success points (95% paired interval)', 8, 18, 0.5)
  for tick in np.linspace(-span, span, 5):
    x = to_x(tick)
    img[top - 6:h - 30, x] = 200 if tick else 0
    text(f'{100 * tick:+.0f}', x - 12, h - 12)
  for i, (name, r, family) in enumerate(rows):
    y = top + row_h * (i + family) + row_h // 2   # a blank row between tasks and families
    lo, hi, d = r['difference_low'], r['difference_high'], r['difference']
    colour = (40, 80, 200) if lo > 0 else (200, 40, 40) if hi < 0 else (120, 120, 120)
    img[y - 1:y + 2, to_x(lo):to_x(hi) + 1] = colour
    cv2.circle(img, (to_x(d), y), 4, colour, -1)
    for end, edge in ((lo, -span), (hi, span)):
      if (end < edge) if edge < 0 else (end > edge):
        cv2.arrowedLine(img, (to_x(0.8 * edge), y), (to_x(edge), y), colour, 1, tipLength=0.6)
    n = r['episodes']
    label = f'{name} ({n}): {100 * r["a_successes"] / n:.1f} vs {100 * r["b_successes"] / n:.1f}'
    text(label, 8, y + 5, 0.42, (20, 20, 120) if family else (0, 0, 0))
  return img


def line_figure(curves: list[np.ndarray], h=200, step_px=60, ymax=1.2) -> np.ndarray:
  """Each curve [T] (NaN = missing) over generation steps 1..T, y in [0, ymax]."""
  t = max((len(c) for c in curves), default=1)
  w = 50 + step_px * max(t - 1, 1) + 30
  img = _canvas(h, w)
  x0, y0, y1 = 40, 10, h - 20
  _axes(img, x0, y0, w - 10, y1)
  yline = y1 - int(round(1.0 / ymax * (y1 - y0)))
  img[yline, x0:w - 10:2] = (120, 120, 120)        # the ground-truth goal's level (ratio 1)
  for k, c in enumerate(curves):
    col = PALETTE[k % len(PALETTE)]
    pts = [(x0 + 10 + i * step_px, y1 - int(round(np.clip(v / ymax, 0, 1) * (y1 - y0))))
           for i, v in enumerate(c) if np.isfinite(v)]
    for (xa, ya), (xb, yb) in zip(pts, pts[1:]):
      n = max(abs(xb - xa), abs(yb - ya), 1)
      for s in np.linspace(0, 1, n + 1):
        x, y = int(round(xa + s * (xb - xa))), int(round(ya + s * (yb - ya)))
        img[max(y - 1, 0):y + 2, x:x + 1] = col
    for x, y in pts:
      img[max(y - 3, 0):y + 4, max(x - 3, 0):x + 4] = col
  return img


def loss_curves(workdir: str, points: int = 60) -> dict[str, np.ndarray]:
  """{stage: loss [points] divided by its first logged value} from <workdir>/<stage>/logs/metrics.jsonl
  (resumed runs append to the same file; a stage's rows are sorted by step, later duplicates win)."""
  out = {}
  for path in sorted(glob.glob(os.path.join(workdir, '*', 'logs', 'metrics.jsonl'))):
    by_step = {}
    with open(path) as f:
      for line in f:
        row = json.loads(line)
        if 'loss' in row:
          by_step[int(row['step'])] = float(row['loss'])
    if len(by_step) < 2:
      continue
    loss = np.array([by_step[k] for k in sorted(by_step)])
    idx = np.linspace(0, len(loss) - 1, min(points, len(loss))).round().astype(int)
    out[path.split(os.sep)[-3]] = loss[idx] / loss[0]
  return out


def chain_figure(rows: list[np.ndarray], pad=2) -> np.ndarray:
  """rows: each [T, H, W, 3] (frames left to right); rows stacked, white gaps."""
  t = max(r.shape[0] for r in rows)
  h, w = rows[0].shape[1:3]
  img = _canvas(len(rows) * (h + pad) + pad, t * (w + pad) + pad)
  for i, r in enumerate(rows):
    for j in range(r.shape[0]):
      img[pad + i * (h + pad): pad + i * (h + pad) + h, pad + j * (w + pad): pad + j * (w + pad) + w] = r[j]
  return img


def chain_rows(recs: dict, method: str, episodes: int = 2, view: int = 0) -> tuple[list[np.ndarray], list[str], str]:
  """Fig. 4 rows for the first generative record with images: generated subgoals, what the robot
  reached, and the oracle's keyframes when the oracle_subgoal record of the same episodes exists."""
  for (m, task, level, seed), (a, doc) in sorted(recs.items()):
    if m != method or 'subgoals' not in a or not a['subgoals'].any():
      continue
    gt = _gt_for(recs, m, task, level, seed)
    rows, labels = [], []
    for e in range(min(episodes, a['subgoals'].shape[0])):
      n = max(int(a['steps'][e]), 1)
      x0 = a['observations'][e, :1, view]
      rows.append(np.concatenate([x0, a['subgoals'][e, :n, view]]))
      labels.append(f'episode {int(a["episode_index"][e])}: x_0 then {method} subgoals')
      rows.append(a['observations'][e, : n + 1, view])
      labels.append(f'episode {int(a["episode_index"][e])}: observations x_0..x_{n} (what the policy reached)')
      if gt is not None:
        ng = max(int(gt['steps'][e]), 1)
        rows.append(np.concatenate([gt['observations'][e, :1, view], gt['subgoals'][e, :ng, view]]))
        labels.append(f'episode {int(a["episode_index"][e])}: x_0 then the oracle\'s keyframes (ground truth)')
    return rows, labels, f'{task} {level} eval seed {seed}'
  return [], [], ''


# ----------------------------------------------------------------------------------------- report

def build_report(evals: list[dict], recs: dict, nets: dict | None, fig_dir: str, out_md: str) -> str:
  from envs.tabletop import render
  os.makedirs(fig_dir, exist_ok=True)
  rel = lambda p: os.path.relpath(p, os.path.dirname(os.path.abspath(out_md)))
  md = ['Generated by `python -m experiments.report`; every number below comes from the saved evaluation '
        'JSON and per-episode records listed at the end. Rows marked "(paper)" are the CoTDiffusion '
        "paper's Table 1 (L1 success, %), quoted for comparison, not reproduced here.", '']
  for level in LEVELS:
    t = success_table(evals, level)
    if t:
      md += [f'## Success rate (%) at {level}', '',
             'Mean ± sample std over eval seeds; Wilson 95% interval of the pooled episodes; clipped = '
             'fraction of actions the env clipped; reach err = distance between where objects ended and '
             'where the subgoal shows them.', '', t, '']
  # Fig. 6: generalization bars (overall success per level, one colour per method).
  methods = sorted({method_label(e) for e in evals})
  vals = np.full((len(LEVELS), len(methods)), np.nan)
  bar_version = {}
  rows_alike = collections.Counter((e.get('level'), method_label(e), benchmark_of(e)) for e in evals)
  # One bar per (level, method): the row of the newest benchmark version (oldest first, so it wins);
  # of several rows on that version, the last one given. The caption then names its file.
  for e in sorted(evals, key=lambda e: _version_sort_key(benchmark_of(e)), reverse=True):
    if e.get('level') in LEVELS:
      m = method_label(e)
      vals[LEVELS.index(e['level']), methods.index(m)] = e['summary']['families']['overall']['mean']
      which = benchmark_of(e)
      if rows_alike[(e['level'], m, which)] > 1 and e.get('_file'):
        which += f" ({os.path.splitext(os.path.basename(e['_file']))[0]})"
      bar_version[(e['level'], m)] = which
  if np.isfinite(vals).any():
    p = os.path.join(fig_dir, 'fig6_generalization.png')
    render.write_png(p, bar_figure(list(LEVELS), methods, vals))
    legend = ', '.join(f'{m}: RGB{tuple(int(c) for c in PALETTE[i % len(PALETTE)])}' for i, m in enumerate(methods))
    versions = '; '.join(f'{lv}: ' + ', '.join(f'{m} {bar_version[(lv, m)]}' for m in methods if (lv, m) in bar_version)
                         for lv in LEVELS if any((lv, m) in bar_version for m in methods))
    md += ['## Generalization (Fig. 6)', '', f'![generalization]({rel(p)})', '',
           f'Overall success (0-100 %, grid every 20 %) per level, left to right {", ".join(LEVELS)}; bars: {legend}. '
           f'Each bar is the newest benchmark version measured for it, of several rows on it the last given, named '
           f'by its file ({versions}); its episodes and seeds are in '
           'the tables above.', '']
  # Fig. 4: subgoal chains beside ground truth.
  gen_methods = [m for m in methods if m not in ('abstract', 'oracle_subgoal')] or ['cotdiff']
  for m in gen_methods[:1]:
    rows, labels, where = chain_rows(recs, m)
    if rows:
      p = os.path.join(fig_dir, f'fig4_chains_{m}.png')
      render.write_png(p, chain_figure(rows))
      md += ['## Subgoal chains (Fig. 4)', '', f'![chains]({rel(p)})', '', f'{where}, top view. Rows, top to bottom:', '']
      md += [f'{i + 1}. {lab}' for i, lab in enumerate(labels)] + ['']
  if nets is not None:
    rows, curves = image_metrics(recs, nets)
    md += ['## Image fidelity (Table 3) and state-grounded score', '',
           f"FID and KID of generated subgoals against the oracle's keyframes of the same episodes "
           f"(closed loop: each subgoal from the current observation), features: **{nets['names']['features']}**"
           f"{'' if nets.get('feature_fn') is not None else ' (not used: it did not load, below)'}. "
           'FID depends on the sample counts (reported); compare only at equal n; prefer KID for small sets. '
           f"State-grounded score: fraction of subgoals whose every object the {nets['names']['probe']} reads "
           'within 0.05 m of where the oracle has it after the same step, counted only at steps the '
           "method's run took from the oracle run's state (every object within 0.05 m of it; after a "
           "divergence the oracle's next keyframe belongs to another scene); objects placed: the same per "
           "object, over every valid object of those subgoals"
           f"{'' if nets.get('decode_fn') is not None else ' (not measured: the probe did not load, below)'}.", '', fidelity_table(rows, nets), '',
           'Metric nets (frozen):', '', checksum_lines(nets), '']
    if curves:
      from envs.tabletop import config as envcfg
      p = os.path.join(fig_dir, 'fig5_instruction_following.png')
      names = sorted(curves)
      render.write_png(p, line_figure([curves[n]['mean'] for n in names]))
      legend = ', '.join(f'{n}: RGB{tuple(int(c) for c in PALETTE[i % len(PALETTE)])}' for i, n in enumerate(names))
      md += ['## Instruction following per generation step (Fig. 5)', '', f'![instruction following]({rel(p)})', '',
             f"mean score(subgoal t, prompt) / mean score(ground-truth final goal image, prompt) over the "
             f"episodes with a step t, with the **{nets['names']['contrastive']}**; grey dashes = 1 (the "
             f"goal's own score); y from 0 to 1.2. {legend}. A ratio of means, not a mean of per-episode "
             f"ratios: the model's cosine score of a final image comes near 0 in some episodes, and their "
             f"ratios would dominate. Only episodes the oracle-subgoal run solved (its last frame is the goal "
             f"image); tasks that end where they started are left out ({', '.join(envcfg.ENDS_AT_START)}: "
             f"their final frame shows x_0's layout).", '',
             '| method | ' + ' | '.join(f'step {i + 1}' for i in range(max(len(c['mean']) for c in curves.values()))) + ' |',
             '|---|' + '---|' * max(len(c['mean']) for c in curves.values())]
      for n in names:
        c = curves[n]
        md.append(f'| {n} | ' + ' | '.join(f'{v:.3f} (n={k})' if np.isfinite(v) else 'n/a'
                                          for v, k in zip(c['mean'], c['count'])) + ' |')
      md.append('')
  else:
    md += ['_Image fidelity, state-grounded score and instruction following need --metric_nets '
           '(python -m experiments.train_metric_nets)._', '']
  md += ['## Sources', ''] + [f"- `{e['_file']}`: {e['method']} {e.get('level')} tasks {','.join(e.get('tasks', []))}, "
                              f"command `{e.get('command', '?')}`, commit {e.get('git_commit', '?')}, "
                              f"benchmark {benchmark_of(e)}"
                              for e in evals]
  text = kept_preamble(out_md) + GENERATED_MARKER + '\n\n' + '\n'.join(md) + '\n'
  os.makedirs(os.path.dirname(os.path.abspath(out_md)), exist_ok=True)
  tmp = out_md + '.tmp'
  with open(tmp, 'w') as f:
    f.write(text)
  os.replace(tmp, out_md)
  return text


# Everything above this line of the output file is written by hand and kept; everything below it is
# regenerated. Why: docs/results.md carries the session notes that explain its rows, and a plain
# rewrite would delete them.
GENERATED_MARKER = '<!-- experiments.report: everything below this line is generated; edit above it -->'


def _has_marker(path: str) -> bool:
  with open(path) as f:
    return GENERATED_MARKER in f.read()


def kept_preamble(out_md: str) -> str:
  """The hand-written text above GENERATED_MARKER in an existing out_md; a new file, or one without the
  marker, gets only a title (an existing file without it is refused by main, not overwritten)."""
  if os.path.isfile(out_md):
    with open(out_md) as f:
      old = f.read()
    if GENERATED_MARKER in old:
      return old[:old.index(GENERATED_MARKER)]
  return '# Results\n\n'


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--evals', default=os.path.join('runs', 'eval'))
  ap.add_argument('--records', default=None, help='records dir (default: <evals>/records)')
  ap.add_argument('--metric_nets', default=None)
  ap.add_argument('--out', default=os.path.join('docs', 'results.md'))
  ap.add_argument('--fig_dir', default=os.path.join('docs', 'img', 'results'))
  ap.add_argument('--overwrite', action='store_true',
                  help='replace an --out file that has no generated-part marker (its text is lost)')
  ap.add_argument('--loss_curves', default=None, metavar='WORKDIR',
                  help='instead of the report: one PNG (--loss_png) of every stage\'s normalised loss in WORKDIR')
  ap.add_argument('--loss_png', default=os.path.join('docs', 'img', 'training', 'losses.png'))
  args = ap.parse_args(argv)
  if args.loss_curves:
    from envs.tabletop import render
    curves = loss_curves(args.loss_curves)
    if not curves:
      print(f'no <stage>/logs/metrics.jsonl with losses under {args.loss_curves!r}', file=sys.stderr)
      return 1
    os.makedirs(os.path.dirname(args.loss_png) or '.', exist_ok=True)
    render.write_png(args.loss_png, line_figure(list(curves.values()), step_px=6, ymax=1.1))
    for k, (name, c) in enumerate(curves.items()):
      print(f'{name}: colour RGB{tuple(int(v) for v in PALETTE[k % len(PALETTE)])}, loss ratio last/first {c[-1]:.3f}')
    print(f'wrote {args.loss_png}')
    return 0
  if os.path.isfile(args.out) and not args.overwrite and not _has_marker(args.out):
    print(f'{args.out} exists and has no line {GENERATED_MARKER!r}: its text would be lost. Add that line '
          'where the generated part should start (everything above it is kept), or pass --overwrite',
          file=sys.stderr)
    return 1
  evals = load_evals(args.evals)
  rec_dir = args.records or (os.path.join(args.evals, 'records') if os.path.isdir(args.evals) else '')
  recs = load_record_set(rec_dir) if rec_dir and os.path.isdir(rec_dir) else {}
  if not evals and not recs:
    print(f'no evaluation JSON in {args.evals!r} and no records: run experiments.evaluate --json first',
          file=sys.stderr)
    return 1
  nets = None
  if args.metric_nets:
    from cotdiff_jax.metrics import validate as val
    # The metrics of the nets that passed validation; one that did not is named in the report, not used.
    nets = val.load_metric_nets(args.metric_nets, partial=True)
    for name, why in nets['unavailable'].items():
      print(f'WARNING: metric net {name} not used ({val.NET_USES[name]} left out): {why}', file=sys.stderr)
  build_report(evals, recs, nets, args.fig_dir, args.out)
  print(f'wrote {args.out} and figures in {args.fig_dir}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
