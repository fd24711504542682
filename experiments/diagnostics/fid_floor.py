"""The sampling floor of an FID table: FID / KID of the true next keyframes of one set of eval episodes
against those of another set of the same size, per task family, with the features experiments.fidelity
uses. FID is biased at small n, so a planner's FID means something only beside this floor at the same n
(a perfect planner would score about the floor, not 0).

  python -m experiments.diagnostics.fid_floor --ckpt_dir releases/cpu_tiny_scene --task rearrange \
      --episodes 64 --metric_nets releases/metric_nets_tiny_768 --seeds 1,2

The reference set is experiments.fidelity's (eval seed --seed, its first --episodes episodes per task);
each of --seeds gives one other set of the same episode count. The planner is not run: --ckpt_dir only
fixes the env (image size, views) that the episodes are rendered with.
"""
from __future__ import annotations

import json

from absl import app, flags

from cotdiff_jax import eval as evallib
from experiments import cli

_CONFIG = cli.define_config('eval')
_TASK = flags.DEFINE_string('task', None, "task, comma list, family or 'all'")
_EPISODES = flags.DEFINE_integer('episodes', None, 'eval episodes per task and set')
_SEED = flags.DEFINE_integer('seed', 0, "the reference set's evaluation seed (experiments.fidelity's --seed)")
_SEEDS = flags.DEFINE_list('seeds', ['1', '2'], 'evaluation seeds of the other sets, each compared to --seed')
_BATCH = flags.DEFINE_integer('batch', None, 'episodes per batch')
_CKPT = flags.DEFINE_string('ckpt_dir', None, 'a release or workdir whose env config renders the episodes')
_METRIC_NETS = flags.DEFINE_string('metric_nets', None, 'frozen metric nets dir (feature net)')
_JSON = flags.DEFINE_string('json', None, 'write the results here')


def true_next_keyframes(run, task, level, seed, episodes, batch):
  """u8 [M, V, H, W, 3]: x_{k+1} of every step the oracle made in the first `episodes` eval episodes of
  `seed` (the reference half of chains.pairs)."""
  import jax
  import numpy as np
  from cotdiff_jax.eval import chains as chainlib
  from envs import rollout
  out = []
  for start in range(0, episodes, batch):
    n = min(batch, episodes - start)
    chain = jax.device_get(run(rollout.episode_keys(task, level, 'eval', seed, start, n)))
    out.append(chainlib.pairs(np.asarray(chain['frames'])[:, 1:], chain)[1])
  return np.concatenate(out)


def main(argv):
  del argv
  c = _CONFIG.value
  cli.apply_plain_flags(c, {'episodes': _EPISODES.value, 'batch': _BATCH.value, 'workdir': _CKPT.value,
                            'metric_nets': _METRIC_NETS.value})
  if _TASK.value:
    c.tasks = evallib.parse_tasks(_TASK.value, c.level)
  if not c.metric_nets:
    raise app.UsageError('fid_floor needs --metric_nets DIR (the feature net experiments.fidelity used)')
  seeds = [int(s) for s in _SEEDS.value]
  if _SEED.value in seeds:
    raise app.UsageError(f'--seeds {seeds} must not hold the reference seed --seed={_SEED.value}')
  from experiments.configs import eval as eval_configs
  eval_configs.validate(c)
  import numpy as np
  from cotdiff_jax.metrics import fid as fidlib, validate as validate_lib
  from envs import rollout
  from envs.tabletop import config as envcfg
  models, _, _ = cli.load_trained(c, ('planner',))
  feature_fn, feature_name, checksum = validate_lib.load_feature_fn(
      c.metric_nets, (len(models.cfg.views), models.cfg.height, models.cfg.width))
  pools = {}
  for task in c.tasks:
    env = eval_configs.make_eval_env(c, task, c.level)
    run = rollout.make_rollout_fn(env)
    fam = envcfg.FAMILY_OF_TASK[task]
    for s in [_SEED.value] + seeds:
      pools.setdefault((fam, s), []).append(
          true_next_keyframes(run, task, c.level, s, c.episodes, c.batch))
  rows = []
  for fam in sorted({f for f, _ in pools}):
    ref = feature_fn(np.concatenate(pools[(fam, _SEED.value)]))
    for s in seeds:
      rows.append(dict(family=fam, seed=s, **fidlib.fid_and_kid(feature_fn(np.concatenate(pools[(fam, s)])), ref)))
  print(f'| family | other seed | FID | KID | n other / n reference |   features: {feature_name}')
  for r in rows:
    print(f"| {r['family']} | {r['seed']} | {r['fid']:.3f} | "
          f"{fidlib.format_kid(r['kid'], r['kid_std'], r['kid_subset'], r['n_generated'], r['n_reference'])} | "
          f"{r['n_generated']} / {r['n_reference']} |")
  if _JSON.value:
    out = {**cli.provenance(), 'what': 'true keyframes of other eval episodes against the reference set',
           'level': c.level, 'split': 'eval', 'reference_seed': _SEED.value, 'seeds': seeds,
           'tasks': list(c.tasks), 'episodes_per_task': c.episodes, 'features': feature_name,
           'features_sha256': checksum, 'rows': rows}
    cli.write_json(_JSON.value, json.loads(json.dumps(out, default=float)))
    print(f'wrote {_JSON.value}')


if __name__ == '__main__':
  cli.run(main)
