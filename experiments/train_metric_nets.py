"""Train, validate and freeze the three benchmark-trained metric nets.

  python -m experiments.train_metric_nets                      # tiny preset, CPU, a few minutes
  python -m experiments.train_metric_nets --preset gpu --out runs/metric_nets
  python -m experiments.train_metric_nets --data data/rearrange_L1_train_s0,data/same_shape_L1_train_s0
  python -m experiments.train_metric_nets --preset gpu --nets probe,contrastive --out runs/metric_nets
      # train two nets, keep the feature net already frozen in --out (same env config, checked)

Train-split oracle rollouts are generated on device (envs.rollout) unless --data names saved datasets;
keyframes of successful episodes are split by episode into train / held-out; each net is trained, then
validated on the held-out episodes (cotdiff_jax/metrics/validate.py) and frozen into --out as
<name>.npz + <name>.json with the sha256 of its params. A net that fails validation is still written
(for inspection) but marked passed=false, and load_frozen refuses it. Exit status 1 if any failed.
The rollouts' keyframes are kept in --data_cache, so a second run (another --nets, or after a cut-off
device call) skips the rollouts.
"""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

PRESETS = {
    'tiny': dict(tasks=('rearrange', 'same_shape'), episodes=96, rollout_batch=16, steps=400, batch=32,
                 feat_steps=300, probe_steps=1000, clip_steps=200,
                 lr=2e-3, feat_widths=(16, 32, 64, 64), feat_dim=64, probe_width=32,
                 clip_widths=(16, 32, 64, 64), clip_dim=64, held_out=0.25),
    'gpu': dict(tasks=('rearrange', 'rearrange_then_restore', 'same_texture', 'same_shape',
                       'manipulate_old_neighbor', 'pick_in_order_then_restore', 'sweep_without_exceeding',
                       'sweep_without_touching'),
                episodes=512, rollout_batch=256, steps=6000, batch=128, lr=1e-3,
                feat_widths=(32, 64, 128, 128), feat_dim=128, probe_width=64,
                clip_widths=(32, 64, 128, 128), clip_dim=128, held_out=0.1),
}
DEFAULT_OUT = os.path.join('runs', 'metric_nets')


def generate_table(tasks, episodes: int, batch: int, seed: int, height: int | None = None,
                   width: int | None = None, views=None) -> tuple[dict, dict]:
  """Oracle rollouts of the train split at L1 -> (keyframe table, env config of the first task)."""
  import jax
  from envs import rollout
  from envs.tabletop import config as envcfg, env as envlib
  from cotdiff_jax.metrics import features as featlib
  from cotdiff_jax.metrics import instruction as instrlib
  tables, pairs, env_cfg, offset = [], [], None, 0
  envs, runs = {}, {}
  for task in tasks:
    cfg = envcfg.env_config(task, 'L1')
    if height:
      cfg.height = height
    if width:
      cfg.width = width
    if views:
      cfg.views = tuple(views)
    envs[task] = envlib.make_env(task, 'L1', cfg)
    runs[task] = rollout.make_rollout_fn(envs[task])
  b = min(batch, episodes)
  b -= b % len(jax.devices()) or 0
  # Every chunk has b episodes, so one executable per task serves them all; the tasks' compiles,
  # most of this function's time, run side by side.
  t0 = time.time()
  exe = rollout.compile_in_parallel(runs, {t: rollout.episode_keys(t, 'L1', 'train', seed, 0, b) for t in tasks})
  print(f'[data] {len(tasks)} rollouts compiled in {time.time() - t0:.1f}s', flush=True)
  for task in tasks:
    env, run = envs[task], runs[task]
    t0 = time.time()
    for start in range(0, episodes, b):
      keys = rollout.episode_keys(task, 'L1', 'train', seed, start, b)
      chain = jax.tree.map(np.asarray, exe[task](run.place(keys)))
      tables.append(featlib.keyframe_table(chain, with_bank=False, episode_offset=offset))
      pairs.append(instrlib.episode_pairs_from_chain(chain, episode_offset=offset))
      offset += b
    print(f'[data] {task}: {episodes} episodes in {time.time() - t0:.1f}s', flush=True)
    env_cfg = env_cfg or envcfg.env_config_dict(env.cfg.to_config_dict()
                                                if hasattr(env.cfg, 'to_config_dict') else env.cfg)
  return featlib.concat_tables(tables, renumber=False), featlib.concat_tables(pairs, renumber=False), env_cfg


def load_table(dirs) -> tuple[dict, dict]:
  from envs import dataset
  from cotdiff_jax.metrics import features as featlib
  from cotdiff_jax.metrics import instruction as instrlib
  tables, pairs, env_cfg, offset = [], [], None, 0
  for d in dirs:
    meta, arrays = dataset.load(d)
    tables.append(featlib.keyframe_table(arrays, with_bank=False, episode_offset=offset))
    pairs.append(instrlib.episode_pairs_from_chain(arrays, episode_offset=offset))
    offset += int(arrays['success'].shape[0])
    env_cfg = env_cfg or meta['env_config']
  return featlib.concat_tables(tables, renumber=False), featlib.concat_tables(pairs, renumber=False), env_cfg


def data_key(tasks, episodes: int, seed: int, height: int | None, width: int | None) -> dict:
  """What fixes the rollouts' keyframes: a saved copy is reused only where every field matches."""
  from envs.tabletop.version import BENCHMARK_VERSION
  return dict(benchmark_version=BENCHMARK_VERSION, tasks=list(tasks), episodes=int(episodes), seed=int(seed),
              height=height, width=width, split='train', level='L1')


def data_cache_path(cache_dir: str, key: dict) -> str:
  import hashlib
  digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
  return os.path.join(cache_dir, f'keyframes_{digest}.npz')


def save_data_cache(path: str, key: dict, table: dict, pairs: dict, env_cfg: dict) -> None:
  """Written whole to a temporary name, then renamed: an interrupted write leaves no file to reuse."""
  os.makedirs(os.path.dirname(path) or '.', exist_ok=True)
  arrays = {f'table/{k}': v for k, v in table.items()}
  arrays.update({f'pairs/{k}': v for k, v in pairs.items()})
  meta = json.dumps(dict(key=key, env_config=env_cfg), sort_keys=True)
  tmp = path + '.tmp.npz'
  np.savez(tmp, __meta__=np.array(meta), **arrays)
  os.replace(tmp, path)


def load_data_cache(path: str, key: dict):
  """(table, pairs, env config) saved under this exact key, or None (no file, or another key)."""
  if not os.path.exists(path):
    return None
  with np.load(path, allow_pickle=False) as z:
    meta = json.loads(str(z['__meta__']))
    if meta['key'] != json.loads(json.dumps(key)):
      return None
    table = {k.split('/', 1)[1]: z[k] for k in z.files if k.startswith('table/')}
    pairs = {k.split('/', 1)[1]: z[k] for k in z.files if k.startswith('pairs/')}
  return table, pairs, meta['env_config']


def kept_nets(out_dir: str, nets, env_hash: str | None = None) -> dict:
  """Summaries of the frozen nets in out_dir that this run does not train (`nets` names those it does).
  Each must exist, match its checksum and (when env_hash is given) come from the same env config, or
  the directory would mix nets of two benchmarks: raises with what is wrong. A kept net that failed
  validation stays failed (load_frozen refuses it to every table) and does not stop the others'
  training: a failed probe must not cost the contrastive model its run."""
  from cotdiff_jax.metrics import validate as val
  kept = {}
  for name in val.NET_NAMES:
    if name in nets:
      continue
    _, meta = val.load_frozen(out_dir, name, require_passed=False)   # raises if missing or tampered with
    if env_hash is not None and meta.get('env_config_hash') != env_hash:
      raise ValueError(f'{out_dir}/{name}.json was trained on env config {meta.get("env_config_hash")}, '
                       f'this run\'s data is {env_hash}: train all three nets (--nets all) or point --out '
                       'at a directory of nets from this config')
    kept[name] = dict(sha256=meta['sha256'], label=meta['label'], validation=meta['validation'], kept=True)
  return kept


def parse_nets(text: str) -> tuple[str, ...]:
  from cotdiff_jax.metrics import validate as val
  if text == 'all':
    return tuple(val.NET_NAMES)
  nets = tuple(n.strip() for n in text.split(',') if n.strip())
  bad = [n for n in nets if n not in val.NET_NAMES]
  if bad or not nets:
    raise ValueError(f'--nets {text!r}: names {bad or "none"}; allowed: all, or a comma list of {list(val.NET_NAMES)}')
  return nets


def train_validate_freeze(table: dict, env_cfg: dict, preset: dict, out_dir: str, seed: int = 0,
                          log_every: int = 100, pairs: dict | None = None, nets=None) -> dict:
  """The whole job on an in-memory keyframe table (and per-episode prompt pairs, by default taken
  from the table's own bank columns); returns the summary written to index.json. `nets` (default all
  three) names the nets to train; the others must already be frozen in out_dir from the same env
  config and are kept as they are (checked before any training)."""
  import jax
  from cotdiff_jax.metrics import features as featlib
  from cotdiff_jax.metrics import validate as val

  views = list(env_cfg.get('views', ['top', 'front']))
  if 'top' not in views:
    raise ValueError(f"the probe reads the top view; env views are {views}")
  top_index = views.index('top')
  train, held = featlib.split_by_episode(table, preset['held_out'], seed)
  print(f'[data] keyframes train {len(train["episode"])} / held-out {len(held["episode"])} '
        f'({len(np.unique(held["episode"]))} held-out episodes)', flush=True)
  key = jax.random.PRNGKey(seed)
  k_feat, k_probe, k_clip = jax.random.split(key, 3)
  from experiments import cli as _cli
  steps, bs, lr = preset['steps'], preset['batch'], preset['lr']
  steps_of = lambda net: preset.get(f'{net}_steps', steps)
  nets = tuple(val.NET_NAMES) if nets is None else tuple(nets)
  # Steps of the nets this run trains only: a kept net's own JSON holds its steps.
  short = {'features': 'feat', 'probe': 'probe', 'contrastive': 'clip'}
  common = dict(env_config=env_cfg, env_config_hash=_env_hash(env_cfg), seed=seed,
                train_keyframes=int(len(train['episode'])), held_out_keyframes=int(len(held['episode'])),
                steps={short[n]: steps_of(short[n]) for n in nets}, batch=bs,
                clip_batch=preset.get('clip_batch', bs),
                git_commit=_cli.git_commit(), command=_cli.command_line())
  summary = {'out': out_dir, 'nets': kept_nets(out_dir, nets, common['env_config_hash'])}
  if 'features' in nets:
    _train_features(train, held, views, preset, steps_of, bs, lr, seed, log_every, k_feat, out_dir, common,
                    summary)
  if 'probe' in nets:
    _train_probe(train, held, top_index, preset, steps_of, bs, lr, seed, log_every, k_probe, out_dir,
                 common, summary)
  if 'contrastive' in nets:
    _train_contrastive(table, held, pairs, preset, steps_of, bs, lr, seed, log_every, k_clip, out_dir,
                       common, summary)
  summary['nets'] = {n: summary['nets'][n] for n in val.NET_NAMES}
  summary['passed'] = all(n['validation']['passed'] for n in summary['nets'].values())
  with open(os.path.join(out_dir, 'index.json'), 'w') as f:
    json.dump(summary, f, indent=1, default=val._json_default)
  return summary


def _train_features(train, held, views, preset, steps_of, bs, lr, seed, log_every, k_feat, out_dir, common,
                    summary):
  from cotdiff_jax.metrics import features as featlib
  from cotdiff_jax.metrics import validate as val
  clock = time.time()
  feat_cfg = dict(widths=list(preset['feat_widths']), feature_dim=preset['feat_dim'])
  h, w = train['images'].shape[2:4]
  featlib.check_resolution(len(views), h, w, len(feat_cfg['widths']))
  fnet = featlib.FeatureNet(tuple(feat_cfg['widths']), feat_cfg['feature_dim'])
  fparams = fnet.init(k_feat, train['images'][:2])['params']
  fparams, fhist = val.fit(lambda p, b: featlib.feature_loss(fnet, p, b), fparams,
                           val.feature_rows(train), steps_of('feat'), bs, lr, seed, log_every, 'features')
  fval = val.validate_features(featlib.make_feature_fn(fnet, fparams), held['images'], seed)
  summary['nets']['features'] = _freeze(out_dir, 'features', fparams, feat_cfg, fval, fhist, common,
                                        featlib.FEATURE_NAME, clock)


def _train_probe(train, held, top_index, preset, steps_of, bs, lr, seed, log_every, k_probe, out_dir, common,
                 summary):
  from cotdiff_jax.metrics import features as featlib
  from cotdiff_jax.metrics import probe as probelib
  from cotdiff_jax.metrics import validate as val
  clock = time.time()
  probe_cfg = dict(width=preset['probe_width'], top_index=top_index, tol_m=probelib.DEFAULT_TOL)
  pnet = probelib.PositionProbe(probe_cfg['width'])
  q = featlib.MAX_PICKABLE
  pparams = pnet.init(k_probe, train['images'][:2, top_index], train['shape'][:2, :q],
                      train['texture'][:2, :q])['params']
  pparams, phist = val.fit(lambda p, b: probelib.probe_loss(pnet, p, b, top_index), pparams,
                           val.probe_rows(train), steps_of('probe'), bs, lr, seed, log_every, 'probe')
  pval = val.validate_probe(probelib.make_decode_fn(pnet, pparams, top_index), held, top_index=top_index)
  summary['nets']['probe'] = _freeze(out_dir, 'probe', pparams, probe_cfg, pval, phist, common,
                                     probelib.PROBE_NAME, clock)


def _train_contrastive(table, held, pairs, preset, steps_of, bs, lr, seed, log_every, k_clip, out_dir, common,
                       summary):
  """One row per episode: the prompt against the episode's final observation."""
  from cotdiff_jax.metrics import instruction as instrlib
  from cotdiff_jax.metrics import validate as val
  from envs.tabletop import prompts
  clock = time.time()
  clip_cfg = dict(vocab_size=prompts.vocab_size(), widths=list(preset['clip_widths']), dim=preset['clip_dim'],
                  max_images=preset.get('max_images', 6))
  cnet = instrlib.PromptImageModel(clip_cfg['vocab_size'], tuple(clip_cfg['widths']), clip_cfg['dim'],
                                   clip_cfg['max_images'])
  pairs = pairs if pairs is not None else instrlib.episode_pairs(table)
  is_held = np.isin(pairs['episode'], np.unique(held['episode']))
  tr_pairs = {k: v[~is_held] for k, v in pairs.items() if k != 'episode'}
  ho_pairs = {k: v[is_held] for k, v in pairs.items() if k != 'episode'}
  init_b = {k: v[:2] for k, v in tr_pairs.items()}
  cparams = cnet.init(k_clip, init_b['final'], init_b['prompt_tokens'], init_b['prompt_img_ref'],
                      init_b['prompt_mask'], init_b['bank_images'], init_b['bank_mask'])['params']
  # A contrastive row encodes 1 + max_images images, so its batch may be set apart (clip_batch).
  cbs = min(preset.get('clip_batch', bs), len(tr_pairs['final']))
  cparams, chist = val.fit(lambda p, b: instrlib.contrastive_loss(cnet, p, b), cparams, tr_pairs,
                           steps_of('clip'), cbs, lr, seed, log_every, 'contrastive')
  cval = val.validate_contrastive(instrlib.make_embed_fns(cnet, cparams), ho_pairs)
  summary['nets']['contrastive'] = _freeze(out_dir, 'contrastive', cparams, clip_cfg, cval, chist, common,
                                           instrlib.CONTRASTIVE_NAME, clock)


def _freeze(out_dir, name, params, cfg, validation, history, common, label, started=None):
  from cotdiff_jax.metrics import validate as val
  meta = dict(label=label, config=cfg, validation=validation, history=history[-3:], **common)
  if started is not None:
    meta['seconds'] = round(time.time() - started, 1)
  checksum = val.save_frozen(out_dir, name, params, meta)
  flag = 'PASSED' if validation['passed'] else 'FAILED'
  shown = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in validation.items()}
  print(f'[{name}] validation {flag} ({meta.get("seconds", "?")}s): {shown}  sha256 {checksum[:16]}',
        flush=True)
  return dict(sha256=checksum, label=label, validation=validation)


def _env_hash(env_cfg: dict) -> str:
  import hashlib
  return hashlib.sha256(json.dumps(env_cfg, sort_keys=True).encode()).hexdigest()[:16]


def main(argv=None) -> int:
  import argparse
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--preset', default='tiny', choices=sorted(PRESETS))
  ap.add_argument('--tasks', default=None, help='comma-separated tasks (default: the preset\'s)')
  ap.add_argument('--episodes', type=int, default=None, help='train-split episodes per task')
  ap.add_argument('--steps', type=int, default=None, help='optimizer steps per net')
  for net, what in (('feat', 'feature net'), ('probe', 'probe'), ('clip', 'contrastive model')):
    ap.add_argument(f'--{net}_steps', type=int, default=None, help=f'optimizer steps of the {what} (over --steps)')
  ap.add_argument('--clip_batch', type=int, default=None,
                  help="the contrastive model's batch (default: the preset's batch); each row is 1 + 6 images")
  ap.add_argument('--data', default=None, help='comma-separated saved dataset dirs instead of rollouts')
  ap.add_argument('--data_cache', default=os.path.join('runs', 'metric_nets_data'),
                  help="the rollouts' keyframes are saved here and reused by a later run with the same tasks, "
                       "episodes, seed, resolution and benchmark version (about 4 GB at the gpu preset); "
                       "'' turns it off")
  ap.add_argument('--height', type=int, default=None)
  ap.add_argument('--width', type=int, default=None)
  ap.add_argument('--seed', type=int, default=7, help='train-split seed stream for the metric data')
  ap.add_argument('--out', default=DEFAULT_OUT)
  ap.add_argument('--nets', default='all',
                  help='nets to train: all, or a comma list of features, probe, contrastive; the others are '
                       'kept from --out, which must hold them frozen from the same env config (a kept net '
                       'that failed validation stays failed)')
  args = ap.parse_args(argv)
  try:
    nets = parse_nets(args.nets)
  except ValueError as e:
    ap.error(str(e))
  preset = dict(PRESETS[args.preset])
  if args.tasks:
    preset['tasks'] = tuple(args.tasks.split(','))
  for k in ('episodes', 'steps'):
    if getattr(args, k):
      preset[k] = getattr(args, k)
      if k == 'steps':
        for n in ('feat', 'probe', 'clip'):
          preset.pop(f'{n}_steps', None)
  for k in ('feat_steps', 'probe_steps', 'clip_steps', 'clip_batch'):
    v = getattr(args, k)
    if v is not None:
      if v < 1:
        ap.error(f'--{k} must be at least 1, got {v}')
      preset[k] = v
  try:   # before the rollouts, so a missing net fails in seconds; the env config is checked on the data
    kept = kept_nets(args.out, nets)
  except (FileNotFoundError, ValueError) as e:
    ap.error(f'--nets {args.nets} keeps the other nets from --out {args.out}, which cannot: {e}')
  for name, k in kept.items():
    if not k['validation'].get('passed', False):
      print(f'[{name}] kept as it is in {args.out}, FAILED validation (unusable until retrained with '
            f'--nets {name}): {k["validation"]}', flush=True)
  t0 = time.time()
  if args.data:
    table, pairs, env_cfg = load_table(args.data.split(','))
  else:
    key = data_key(preset['tasks'], preset['episodes'], args.seed, args.height, args.width)
    path = data_cache_path(args.data_cache, key) if args.data_cache else None
    cached = load_data_cache(path, key) if path else None
    if cached:
      table, pairs, env_cfg = cached
      print(f'[data] reusing the keyframes of an earlier run with the same rollouts: {path}', flush=True)
    else:
      table, pairs, env_cfg = generate_table(preset['tasks'], preset['episodes'], preset['rollout_batch'],
                                             args.seed, args.height, args.width)
      if path:
        save_data_cache(path, key, table, pairs, env_cfg)
        print(f'[data] keyframes saved for a later run (--nets, say) to reuse: {path}', flush=True)
  summary = train_validate_freeze(table, env_cfg, preset, args.out, seed=0, pairs=pairs, nets=nets)
  print(f'[done] {time.time() - t0:.0f}s; nets in {args.out} '
        f'({"all passed" if summary["passed"] else "SOME FAILED validation"})')
  return 0 if summary['passed'] else 1


if __name__ == '__main__':
  sys.exit(main())
