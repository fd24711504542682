"""Anchors of an FID table, per task family, with the features experiments.fidelity uses, on its
reference set (eval seed --seed, the first --episodes episodes per task: the true next keyframes):

* other episodes: the true next keyframes of another set of eval episodes of the same size (each of
  --seeds). FID is biased at small n, so this says what FID sets of real keyframes of different scenes
  score at this n. It is not a floor for a planner, whose subgoals show the very scenes of the
  reference pairs and can score below it (session 42).
* a still planner: every subgoal the frame it starts from, so no change is drawn: x_k for subgoal k in
  teacher-forced mode, x_0 for every subgoal in autoregressive mode. A planner that does not beat this
  has not learnt to imagine the step. --features_out keeps its features in fidelity's format, so that
  `experiments.compare PLANNER.npz STILL.npz` pairs a planner against it.

  python -m experiments.diagnostics.fid_floor --ckpt_dir releases/cpu_tiny_scene --task rearrange \
      --episodes 64 --metric_nets releases/metric_nets_tiny_768 --seeds 1,2 --features_out still.npz

The planner is not run: --ckpt_dir only fixes the env (image size, views) the episodes are rendered with.
"""
from __future__ import annotations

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
_FEATURES_OUT = flags.DEFINE_string('features_out', None, "the still planner's features (.npz, fidelity's format)")

STILL_SOURCE = {'teacher_forced': 'x_k', 'autoregressive': 'x_0'}


def keyframe_sets(run, task, level, seed, episodes, batch) -> dict:
  """u8 [M, V, H, W, 3] each, over every step the oracle made in the first `episodes` eval episodes of
  `seed`: 'reference' x_{k+1} (the true half of chains.pairs), 'teacher_forced' x_k and 'autoregressive'
  x_0 (the still planner's subgoal k in each mode)."""
  import jax
  import numpy as np
  from cotdiff_jax.eval import chains as chainlib
  from envs import rollout
  out = {'reference': [], 'teacher_forced': [], 'autoregressive': []}
  for start in range(0, episodes, batch):
    n = min(batch, episodes - start)
    chain = jax.device_get(run(rollout.episode_keys(task, level, 'eval', seed, start, n)))
    frames = np.asarray(chain['frames'])
    current, ref = chainlib.pairs(frames[:, :-1], chain)
    first, _ = chainlib.pairs(np.broadcast_to(frames[:, :1], frames[:, 1:].shape), chain)
    out['reference'].append(ref)
    out['teacher_forced'].append(current)
    out['autoregressive'].append(first)
  return {k: np.concatenate(v) for k, v in out.items()}


def main(argv):
  del argv
  c = _CONFIG.value
  cli.apply_plain_flags(c, {'episodes': _EPISODES.value, 'batch': _BATCH.value, 'workdir': _CKPT.value,
                            'metric_nets': _METRIC_NETS.value})
  if _TASK.value:
    c.tasks = evallib.parse_tasks(_TASK.value, c.level)
  if not c.metric_nets:
    raise app.UsageError('fid_floor needs --metric_nets DIR (the feature net experiments.fidelity used)')
  cli.check_features_out(_FEATURES_OUT.value)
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
      sets = keyframe_sets(run, task, c.level, s, c.episodes, c.batch)
      for kind in (sets if s == _SEED.value else ('reference',)):
        pools.setdefault((fam, s, kind), []).append(sets[kind])
  rows, still_features = [], {}
  for fam in sorted({f for f, _, _ in pools}):
    ref = feature_fn(np.concatenate(pools[(fam, _SEED.value, 'reference')]))
    for s in seeds:
      rows.append(dict(family=fam, against='other episodes', seed=s,
                       **fidlib.fid_and_kid(feature_fn(np.concatenate(pools[(fam, s, 'reference')])), ref)))
    for mode, source in STILL_SOURCE.items():
      still = feature_fn(np.concatenate(pools[(fam, _SEED.value, mode)]))
      still_features[f'{fam}/{mode}/generated'], still_features[f'{fam}/{mode}/reference'] = still, ref
      rows.append(dict(family=fam, against=f'still planner ({mode}: {source})', seed=_SEED.value,
                       **fidlib.fid_and_kid(still, ref)))
  print(f'| family | set | seed | FID | KID | n / n reference |   features: {feature_name}')
  for r in rows:
    print(f"| {r['family']} | {r['against']} | {r['seed']} | {r['fid']:.3f} | "
          f"{fidlib.format_kid(r['kid'], r['kid_std'], r['kid_subset'], r['n_generated'], r['n_reference'])} | "
          f"{r['n_generated']} / {r['n_reference']} |")
  out = {**cli.provenance(), 'what': 'true keyframes of other eval episodes, and a still planner, against the '
         'reference set', 'method': 'still', 'label': 'still', 'level': c.level, 'split': 'eval',
         'eval_seed': _SEED.value, 'reference_seed': _SEED.value, 'seeds': seeds, 'tasks': list(c.tasks),
         'episodes_per_task': c.episodes, 'features': feature_name, 'features_sha256': checksum, 'rows': rows}
  cli.write_fid_outputs(out, still_features, _FEATURES_OUT.value, _JSON.value)


if __name__ == '__main__':
  cli.run(main)
