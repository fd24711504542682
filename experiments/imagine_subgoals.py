"""Add the planner's own teacher-forced subgoals to a train dataset, for training F on what it will see.

  python -m experiments.imagine_subgoals --ckpt_dir releases/cpu_tiny_constraints \
      --data data/sweep_without_exceeding_tiny_train --out data/sweep_without_exceeding_tiny_imagined

Why: F is trained on (x_k, x_{k+1}) with the oracle's true keyframes, but in the closed loop it gets the
planner's x^_{k+1}. At tiny scale the two differ most where it matters: on the sweeps F's push end,
decoded from a teacher-forced subgoal, lands a median 0.24-0.29 m from the oracle's (0.003-0.009 m from
the true keyframe; experiments/diagnostics/policy_on_subgoals.py, docs/training.md session 26).

For every episode and step k of --data: subgoal k = E(x_0, x_k, P), sampled with the eval config's
planner settings (--config.planner.*) and the key fold_in(fold_in(key(--seed), episode), k). The
output is a copy of the dataset (same env config, split and fields) with one more field,
`planner_subgoals` u8 [N, V, H, W, 3] (zeros past the episode's last step), and meta.json's
`imagined` block naming the source dataset, the planner (its checkpoint's sha256), the settings and the
seed (docs/data_format.md). Shards are written atomically; rerunning the same command resumes, and a
different request on the same --out is refused. Train F on it with --config.policy.imagined=P
(experiments/configs/train.py).
"""
from __future__ import annotations

import os
import time

from absl import app, flags

from cotdiff_jax.data import IMAGINED_FIELD as FIELD
from experiments import cli

_CONFIG = cli.define_config('eval')
_CKPT = flags.DEFINE_string('ckpt_dir', None, 'training workdir or release dir with a diffusion stage')
_DATA = flags.DEFINE_string('data', None, 'train dataset written by experiments.generate_data')
_OUT = flags.DEFINE_string('out', None, 'output dataset directory')
_SEED = flags.DEFINE_integer('seed', 0, 'sampler seed')
_PROGRESS = flags.DEFINE_bool('progress', True, 'progress bar')


def imagined_meta(source_meta: dict, source_dir: str, planner: dict, settings: dict, seed: int) -> dict:
  meta = dict(source_meta, fields=None)
  meta['imagined'] = {'source': os.path.normpath(source_dir), 'source_env_hash': source_meta['env_hash'],
                      'planner': planner, 'settings': settings, 'seed': seed, 'mode': 'teacher_forced'}
  return meta


def main(argv):
  del argv
  for name, flag in (('--ckpt_dir', _CKPT), ('--data', _DATA), ('--out', _OUT)):
    if not flag.value:
      raise app.UsageError(f'{name} is required')
  if os.path.normpath(_DATA.value) == os.path.normpath(_OUT.value):
    raise app.UsageError('--out must differ from --data: the source dataset is never rewritten')
  c = _CONFIG.value
  c.workdir = _CKPT.value
  from experiments.configs import eval as eval_configs
  eval_configs.validate(c)
  from envs import dataset
  src = dataset.open_meta(_DATA.value)
  if src['split'] != 'train':
    raise app.UsageError(f"{_DATA.value}: split {src['split']!r}; F trains only on the train split")
  if FIELD in src['fields']:
    raise app.UsageError(f'{_DATA.value} already holds {FIELD}')
  from tqdm import tqdm
  from cotdiff_jax import eval as evallib
  from cotdiff_jax.eval import chains as chainlib
  models, params, prov = cli.load_trained(c, ('planner',))
  env = src['env_config']
  if (env['height'], env['width']) != (models.cfg.height, models.cfg.width):
    raise app.UsageError(f"{_DATA.value} has {env['height']}x{env['width']} images, the planner "
                         f'{models.cfg.height}x{models.cfg.width}')
  settings = evallib.settings_from_config(c)
  resolved = settings.resolve(models.cfg)
  settings_dict = {'steps': resolved.steps, 'eta': resolved.eta, 'weights': list(resolved.weights)}
  meta = imagined_meta(src, _DATA.value, prov['planner'], settings_dict, _SEED.value)
  writer = dataset.Writer(_OUT.value, meta)
  generate = chainlib.make_generator(models, settings)
  done = set(writer.done_shards())
  size = src['shard_size']
  bar = tqdm(total=src['episodes'], initial=min(len(done) * size, src['episodes']), unit='ep',
             desc=f"imagine {src['task']}", disable=not _PROGRESS.value)
  t0 = time.time()
  for i in range(writer.num_shards):
    if i in done:
      continue
    arrays = dataset.read_shard(_DATA.value, i, src)
    arrays[FIELD] = chainlib.imagined_shard(generate, params['planner'], arrays, i * size, _SEED.value)
    writer.write_shard(i, arrays)
    bar.update(len(arrays['frames']))
  bar.close()
  summary = os.path.join(_DATA.value, dataset.SUMMARY)
  if os.path.exists(summary):
    writer.write_summary(dataset.read_json(summary))
  print(f'[imagine_subgoals] {_OUT.value}: {src["episodes"]} episodes of {src["task"]} with {FIELD} '
        f'({time.time() - t0:.0f} s this run; planner {prov["planner"]["source"]}, sha256 '
        f'{prov["planner"].get("release_sha256", "n/a (a checkpoint)")})')


if __name__ == '__main__':
  cli.run(main)
