"""Image fidelity of generated subgoal chains (the paper's Table 3): FID and KID of E's subgoals against
the oracle's keyframes of the same eval episodes, per task family, teacher-forced and autoregressive
(cotdiff_jax/eval/chains.py says what each means; only the second is what a robot planning from x_0 gets).

  python -m experiments.fidelity --config=experiments/configs/eval.py:gpu --ckpt_dir runs/gpu \
      --task all --episodes 64 --metric_nets runs/metric_nets --json results/fidelity.json
  python -m experiments.fidelity --ckpt_dir releases/cpu_tiny_residual --task rearrange --episodes 64 \
      --metric_nets releases/metric_nets_tiny_768         # the released tiny planner, on a CPU

Features: the benchmark-trained feature net of `experiments.train_metric_nets` (--metric_nets), or
Inception-v3 when --inception names a weights file (.npz, see cotdiff_jax/metrics/features.py); every
output names which. --method susie drops the alignment tokens (the SuSIE-style rows). Sample counts are
printed and written beside every figure: FID is biased at small n, so compare rows only at equal n, and
beside experiments.diagnostics.fid_floor's floor at that n.

Each FID comes with a 95% interval from --bootstrap resamples of its (subgoal, true keyframe) pairs.
--features_out FILE.npz keeps every pair's features (format: docs/metrics.md), so that two planners
evaluated on the same episodes compare pair by pair: `python -m experiments.compare A.npz B.npz`.
"""
from __future__ import annotations

from absl import app, flags

from cotdiff_jax import eval as evallib
from experiments import cli

_CONFIG = cli.define_config('eval')
_TASK = flags.DEFINE_string('task', None, "task, comma list, family or 'all'")
_EPISODES = flags.DEFINE_integer('episodes', None, 'eval episodes per task')
_SEED = flags.DEFINE_integer('seed', 0, 'evaluation seed (eval split)')
_BATCH = flags.DEFINE_integer('batch', None, 'episodes per batch')
_CKPT = flags.DEFINE_string('ckpt_dir', None, 'training workdir or release dir with a diffusion stage')
_METHOD = flags.DEFINE_enum('method', 'cotdiff', ['cotdiff', 'susie'], 'with or without the alignment tokens')
_STEPS = flags.DEFINE_integer('ddim_steps', None, 'DDIM steps per subgoal (0 = model config)')
_METRIC_NETS = flags.DEFINE_string('metric_nets', None, 'frozen metric nets dir (feature net)')
_INCEPTION = flags.DEFINE_string('inception', None, 'Inception-v3 weights .npz (instead of the feature net)')
_JSON = flags.DEFINE_string('json', None, 'write the results here')
_FEATURES_OUT = flags.DEFINE_string('features_out', None, "write every pair's features here (.npz), for "
                                    'experiments.compare of two planners')
_BOOTSTRAP = flags.DEFINE_integer('bootstrap', 500, 'paired bootstrap resamples of each FID interval '
                                  '(0 = none); about 0.3 s each once a set has more pairs than feature dims')
_LABEL = flags.DEFINE_string('label', None, "this planner's name in experiments.compare tables")
_PROGRESS = flags.DEFINE_bool('progress', True, 'progress bar over episodes (--noprogress for log files)')


def main(argv):
  del argv
  c = _CONFIG.value
  cli.apply_plain_flags(c, {'episodes': _EPISODES.value, 'batch': _BATCH.value, 'planner.steps': _STEPS.value,
                            'workdir': _CKPT.value, 'metric_nets': _METRIC_NETS.value})
  if _TASK.value:
    c.tasks = evallib.parse_tasks(_TASK.value, c.level)
  # The method picks the planner too: susie loads the SuSIE-trained stage when the dir has one
  # (eval/__init__._ckpt_dir), not only S's tokens dropped from the CoTDiffusion planner.
  c.method = _METHOD.value
  if _BOOTSTRAP.value < 0 or 0 < _BOOTSTRAP.value < 100:
    raise app.UsageError(f'--bootstrap must be 0 or >= 100 (a 95% interval), got {_BOOTSTRAP.value}')
  cli.check_features_out(_FEATURES_OUT.value)
  if not (c.metric_nets or _INCEPTION.value):
    raise app.UsageError('fidelity needs features: --metric_nets DIR (python -m experiments.train_metric_nets) '
                         'or --inception WEIGHTS.npz')
  from experiments.configs import eval as eval_configs
  eval_configs.validate(c)
  import jax
  import numpy as np
  from cotdiff_jax.eval import chains as chainlib
  from cotdiff_jax.metrics import features as featlib, fid as fidlib
  from envs import rollout
  from envs.tabletop import config as envcfg
  models, params, prov = cli.load_trained(c, ('planner',))
  if _INCEPTION.value:
    feature_fn, feature_name, checksum = featlib.make_inception_feature_fn(_INCEPTION.value), featlib.INCEPTION_NAME, ''
  else:
    from cotdiff_jax.metrics import validate as validate_lib
    feature_fn, feature_name, checksum = validate_lib.load_feature_fn(
        c.metric_nets, (len(models.cfg.views), models.cfg.height, models.cfg.width))
  settings = evallib.settings_from_config(c)
  generate = chainlib.make_generator(models, settings, use_align=_METHOD.value == 'cotdiff')
  pools = {}
  from tqdm import tqdm
  bar = tqdm(total=len(c.tasks) * c.episodes, unit='ep', desc='fidelity', disable=not _PROGRESS.value,
             dynamic_ncols=True)
  for task in c.tasks:
    env = eval_configs.make_eval_env(c, task, c.level)
    run = rollout.make_rollout_fn(env)
    fam = envcfg.FAMILY_OF_TASK[task]
    for start in range(0, c.episodes, c.batch):
      n = min(c.batch, c.episodes - start)
      chain = jax.device_get(run(rollout.episode_keys(task, c.level, 'eval', _SEED.value, start, n)))
      keys = chainlib.sampler_keys(_SEED.value, start, n)
      for mode in chainlib.MODES:
        g, t = chainlib.pairs(generate(params['planner'], chain, keys, mode), chain)
        pools.setdefault((fam, mode), ([], []))
        pools[(fam, mode)][0].append(g)
        pools[(fam, mode)][1].append(t)
      bar.update(n)
    bar.write(f'[fidelity] {task}: {c.episodes} episodes generated')
  bar.close()
  rows, sets = [], {}
  for (fam, mode), (gs, ts) in sorted(pools.items()):
    fg, ft = feature_fn(np.concatenate(gs)), feature_fn(np.concatenate(ts))
    sets[f'{fam}/{mode}/generated'], sets[f'{fam}/{mode}/reference'] = fg, ft
    row = dict(family=fam, mode=mode, **fidlib.fid_and_kid(fg, ft))
    if _BOOTSTRAP.value:
      row.update(fidlib.fid_bootstrap(fg, ft, num_boot=_BOOTSTRAP.value))
    rows.append(row)
  print(f'| family | mode | FID | 95% (paired bootstrap) | KID (± std over subsets) | n generated / n reference |'
        f'   features: {feature_name}')
  for r in rows:
    interval = f"[{r['fid_lo']:.3f}, {r['fid_hi']:.3f}]" if 'fid_lo' in r else '-'
    print(f"| {r['family']} | {r['mode']} | {r['fid']:.3f} | {interval} | "
          f"{fidlib.format_kid(r['kid'], r['kid_std'], r['kid_subset'], r['n_generated'], r['n_reference'])} | "
          f"{r['n_generated']} / {r['n_reference']} |")
  out = {**cli.provenance(), 'method': _METHOD.value, 'label': _LABEL.value, 'level': c.level, 'split': 'eval',
         'eval_seed': _SEED.value, 'tasks': list(c.tasks), 'episodes_per_task': c.episodes,
         'features': feature_name, 'features_sha256': checksum,
         'planner': evallib.settings_dict(settings.resolve(models.cfg)), 'model': prov['planner'], 'rows': rows}
  cli.write_fid_outputs(out, sets, _FEATURES_OUT.value, _JSON.value)


if __name__ == '__main__':
  cli.run(main)
