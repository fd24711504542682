"""Generate oracle keyframe datasets on device.

  python -m experiments.generate_data --task rearrange --episodes 64 --seed 0 --out data/rearrange
  python -m experiments.generate_data --config=experiments/configs/data.py:gpu --task same_shape ...
  python -m experiments.generate_data --task same_texture --config.shuffled_ties=True ...   # selector data

Rerunning the same command on the same --out resumes after the last complete shard; a different
request on an existing directory is refused. Writes DIR/meta.json, DIR/shard_*.npz, DIR/summary.json
(docs/data_format.md).
"""
from __future__ import annotations

import os
import time

from absl import flags

from experiments import cli

_CONFIG = cli.define_config('data')
_TASK = flags.DEFINE_string('task', None, 'task name (envs/tabletop/config.py TASKS)')
_LEVEL = flags.DEFINE_string('level', None, 'generalization level: L1, L2, L3-object, L3-combo')
_SPLIT = flags.DEFINE_string('split', None, 'train or eval (disjoint seed streams)')
_EPISODES = flags.DEFINE_integer('episodes', None, 'number of episodes')
_SEED = flags.DEFINE_integer('seed', None, 'seed stream id')
_OUT = flags.DEFINE_string('out', None, 'output directory (default: data/<task>_<level>_<split>_s<seed>)')


def summarize(data_dir: str, meta: dict) -> dict:
  import numpy as np

  from envs import dataset, rollout
  acc = {k: [] for k in rollout.ORACLE_STAT_FIELDS}
  for i in range(-(-meta['episodes'] // meta['shard_size'])):
    with np.load(os.path.join(data_dir, dataset.shard_name(i)), allow_pickle=False) as z:
      for k in acc:
        acc[k].append(z[k])
  stats = rollout.oracle_stats({k: np.concatenate(v) for k, v in acc.items()})
  return {'task': meta['task'], 'level': meta['level'], 'split': meta['split'], 'seed': meta['seed'],
          **stats, 'env_hash': meta['env_hash'], 'benchmark_version': meta['benchmark_version']}


def generate(cfg, out_dir: str, progress: bool = True) -> dict:
  """Write (or resume) a dataset; returns the summary dict."""
  import jax
  import numpy as np
  from tqdm import tqdm

  from envs import dataset, rollout
  from envs.tabletop import env as envlib
  from experiments.configs import data as data_cfg

  data_cfg.validate(cfg)
  env = envlib.make_env(cfg.task, cfg.level, cfg.env)
  meta = dataset.make_meta(env.cfg, cfg.split, cfg.seed, cfg.episodes, cfg.shard_size)
  shuffled = bool(cfg.get('shuffled_ties', False))
  if shuffled:   # only then: datasets written before the option existed still resume
    meta['oracle_ties'] = 'shuffled'
  writer = dataset.Writer(out_dir, meta)
  run = rollout.make_rollout_fn(env, shuffled_ties=shuffled)
  done = set(writer.done_shards())
  todo = [i for i in range(writer.num_shards) if i not in done]
  bar = tqdm(total=cfg.episodes, initial=min(len(done) * cfg.shard_size, cfg.episodes),
             desc=f'{cfg.task} {cfg.level} {cfg.split}', unit='ep', disable=not progress)
  t_compile = None
  for i in todo:
    start = i * cfg.shard_size
    count = min(cfg.shard_size, cfg.episodes - start)
    parts = []
    for b in range(0, count, cfg.batch_size):
      keys = rollout.episode_keys(cfg.task, cfg.level, cfg.split, cfg.seed, start + b, cfg.batch_size)
      t0 = time.perf_counter()
      chain = jax.tree.map(np.asarray, run(keys))
      if t_compile is None:
        t_compile = time.perf_counter() - t0
      take = min(cfg.batch_size, count - b)
      parts.append({k: v[:take] for k, v in chain.items()})
      bar.update(take)
    writer.write_shard(i, {k: np.concatenate([p[k] for p in parts]) for k in parts[0]})
  bar.close()
  summary = summarize(out_dir, writer.meta)
  # Physics is bit-identical per batch size, not across batch sizes (docs/benchmark.md): record it.
  summary['batch_size'] = int(cfg.batch_size)
  writer.write_summary(summary)
  return summary


def main(argv):
  del argv
  cfg = cli.apply_plain_flags(_CONFIG.value, {
      'task': _TASK.value, 'level': _LEVEL.value, 'split': _SPLIT.value, 'episodes': _EPISODES.value,
      'seed': _SEED.value})
  out = _OUT.value or os.path.join('data', f'{cfg.task}_{cfg.level}_{cfg.split}_s{cfg.seed}')
  s = generate(cfg, out)
  print(f'wrote {s["episodes"]} episodes to {out}: oracle success {s["oracle_success_rate"]:.3f}, '
        f'sampling failures {s["sampling_failed"]}, unsettled keyframes {s["unsettled_fraction"]:.4f}')


if __name__ == '__main__':
  cli.run(main)
