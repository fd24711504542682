"""Closed-loop evaluation, as a library (experiments.evaluate and experiments.quickstart call it).

  models, params, provenance = load_everything(eval_cfg)     # checkpoints, or fresh weights (flagged)
  result = evaluate(eval_cfg, models, params, tasks, settings_from_config(eval_cfg), records_dir)

Modules: rollouts (batched closed-loop episodes -> record arrays), records (npz + json per-episode
records), tables (success per task / family, Wilson intervals, markdown), partial (the resumable
run's partial file). docs/evaluation.md.
"""
from __future__ import annotations

import itertools
import os

import numpy as np


def parse_tasks(spec: str, level: str | None = None):
  """'rearrange,same_shape' | 'family:reasoning' | 'reasoning' | 'all' -> task names. A task name wins
  over the family of the same name ('rearrange' is the task; 'family:rearrange' both rearrange tasks).
  With a level, 'all' and a family mean their tasks that exist at that level (L3-combo has no sweeps),
  so `--task all --level L3-combo` runs what there is; a task named outright is kept, and the config's
  validation says it does not exist there."""
  from envs.tabletop import config as envcfg
  from envs.tabletop.tasks import registry
  at_level = set(registry.tasks_at_level(level)) if level else set(envcfg.TASKS)
  out = []
  for part in spec.split(','):
    part = part.strip()
    fam = part.removeprefix('family:')
    if part == 'all':
      out += [t for t in envcfg.TASKS if t in at_level]
    elif part in envcfg.TASKS:
      out.append(part)
    elif fam in envcfg.FAMILIES:
      out += [t for t in envcfg.TASKS if envcfg.FAMILY_OF_TASK[t] == fam and t in at_level]
    else:
      raise ValueError(f'unknown task or family {part!r}; tasks: {envcfg.TASKS}, families: {envcfg.FAMILIES}')
  if not out:
    raise ValueError(f'--task {spec!r} names no task that exists at {level}: {sorted(at_level)}')
  return tuple(dict.fromkeys(out))


# m: the least block travel of a decoded push that --config.decode_push_travel=-1 ('auto', the default)
# gives, by the frame the acting head was trained in. 'block': 1.2 cm, below the oracle's shortest push
# (1.6 cm over 434 pushes of 192 train episodes) and above F's dithering pushes (106 of the 190 steps of
# the block F's step-limit episodes on sweep_without_exceeding moved the block less); tuned on eval seeds
# 3, 4, 5 (docs/training.md, session 18). 'spatula': off, since 0.5 cm lost on seeds 0-2 (session 16).
AUTO_PUSH_TRAVEL = {'block': 0.012, 'spatula': 0.0}


def push_travel_for(setting: float, models, method: str) -> float:
  """The decode_push_travel a run uses: the setting itself when >= 0, else AUTO_PUSH_TRAVEL of the
  frame of the head that acts (the abstract baseline's for 'abstract', F's for every other method)."""
  if setting >= 0:
    return float(setting)
  return AUTO_PUSH_TRAVEL[models.push_target('abstract' if method == 'abstract' else 'policy')]


def _stage_candidates(c, which: str) -> list:
  """The workdir's stage folders that 'auto' tries for `which`, in order."""
  stage = {'planner': 'diffusion', 'policy': 'policy', 'abstract': 'abstract'}[which]
  # The SuSIE rows use their own trained planner (experiments.train_all stage susie / susie_subprompt)
  # when there is one, else the CoTDiffusion planner with z_align dropped (said in the provenance).
  from cotdiff_jax import planner as planner_lib
  own = planner_lib.PLANNER_STAGE.get(c.method) if which == 'planner' else None
  return ([own] if own else []) + [stage]


def _ckpt_dir(c, which: str) -> str:
  """A stage checkpoint dir or a release dir (experiments.export); 'auto' looks in the workdir for
  <stage>/ckpt (a training run) and then <stage>/manifest.json (a folder of releases, e.g. releases/gpu)."""
  v = c.ckpt[which]
  if v != 'auto':
    return v
  for name in _stage_candidates(c, which):
    d = os.path.join(c.workdir, name, 'ckpt')
    if os.path.isdir(d):
      return d
    r = os.path.join(c.workdir, name)
    if os.path.isfile(os.path.join(r, 'manifest.json')):
      return r
  return ''


def load_weights(directory: str, which: str = 'ema'):
  """(params as numpy, metadata) from a checkpoint dir or a release dir (train.release.load_weights)."""
  from cotdiff_jax.train import release
  return release.load_weights(directory, which)


def _count(tree) -> int:
  import jax
  return int(sum(np.size(x) for x in jax.tree.leaves(tree)))


def _provenance(tree, directory, meta) -> dict:
  """Parameter count, training steps and data of one tree (from its checkpoint metadata)."""
  if not directory:
    return {'source': 'fresh', 'params': _count(tree)}
  keep = ('stage', 'step', 'git_commit', 'env_config_hash', 'saved_at', 'tasks', 'global_batch',
          'policy_head', 'release_sha256', 'release_dtype', 'steps_before', 'examples_before', 'init_from',
          'init_from_benchmark_version', 'init_from_grown', 'init_from_variant')
  out = {'source': os.path.abspath(directory), 'params': _count(tree)}
  out.update({k: meta.get(k) for k in keep if k in meta})
  if (meta.get('env_config') or {}).get('version'):
    out['benchmark_version'] = meta['env_config']['version']   # of the training data
  tc = meta.get('train_config') or {}
  if tc:
    data = dict(tc.get('data') or {})
    if meta.get('tasks'):
      # What it trained on (source.trained_tasks); the config's data.tasks is unused when datasets are read.
      data['tasks'] = list(meta['tasks'])
    out['data'] = data
    out['train_seed'] = tc.get('seed')
    # A continued run (train config init_from) counts the steps of the weights it started from.
    out['total_steps'] = (meta.get('steps_before') or 0) + (meta.get('step') or 0)
    from cotdiff_jax.train import release
    out['examples_seen'] = release.examples_seen_by(meta)
  return out


def load_everything(c, trees=('planner', 'policy', 'abstract')):
  """(models, params, provenance) of `trees`: checkpoints where present, fresh weights elsewhere.
  The model config comes from the first checkpoint found (any of the three), else c.model."""
  import jax
  import ml_collections

  from cotdiff_jax import models as models_lib
  loaded = {}
  for which in ('planner', 'policy', 'abstract'):
    d = _ckpt_dir(c, which)
    loaded[which] = (d, *load_weights(d, c.ckpt.which)) if d else (d, None, {})
  heads = {'policy': 'policy', 'abstract': 'abstract'}
  for which, head in heads.items():
    got = loaded[which][2].get('policy_head')
    if got is not None and got != head:
      raise ValueError(f'checkpoint {loaded[which][0]} holds policy head {got!r}, expected {head!r} '
                       f'(set ckpt.{which} to the right directory)')
  model_cfg = c.model
  for which in ('planner', 'policy', 'abstract'):
    meta = loaded[which][2]
    if meta.get('model_config'):
      model_cfg = ml_collections.ConfigDict(meta['model_config'])
      env = meta.get('env_config') or {}
      # Evaluate with the images and physics the models were trained with.
      for k in ('height', 'width', 'prompt_len', 'subprompt_len'):
        if k in env:
          c.env[k] = env[k]
      if 'physics' in env:
        c.env.physics = ml_collections.ConfigDict(env['physics'])
      break
  model_cfg = model_cfg.copy_and_resolve_references()
  # The policy and the baseline are built from their own checkpoint's sub-config: a planner and a policy
  # trained by different runs may differ there (a policy head changed since the planner was trained).
  for which in ('policy', 'abstract'):
    own = (loaded[which][2].get('model_config') or {}).get(which)
    if own is not None:
      model_cfg[which] = ml_collections.ConfigDict(own)
  if c.views:
    views = tuple(v.strip() for v in c.views.split(','))
    if views != tuple(model_cfg.views) and any(loaded[w][0] for w in loaded):
      raise ValueError(f'--views {views} differs from the views the checkpoints were trained with '
                       f'{tuple(model_cfg.views)}: train single-view models to evaluate single-view')
    model_cfg.views = views
  model_cfg.views = tuple(model_cfg.views)
  from experiments.configs import eval as eval_configs
  model_cfg.dtype = eval_configs.resolve_compute_dtype(c.get('compute_dtype', 'auto'), model_cfg.dtype,
                                                       jax.default_backend())
  # A release trained with the fused kernels (the gpu preset since session 46) is evaluated on the
  # reference ones, the same maths: they run on a CPU, and every evaluation before was measured on them.
  model_cfg = models_lib.with_reference_kernels(model_cfg)
  models = models_lib.make_models(model_cfg)
  if c.get('method') == 'select_subprompt' and 'planner' in trees and not models.has_selector():
    where = loaded['planner'][0]
    if not where:
      # The usual slip: the stage's own folder (runs/x_release/select) given where its parent belongs.
      looked = ', '.join(f'{s}/ckpt, {s}/manifest.json' for s in _stage_candidates(c, 'planner'))
      raise ValueError(f"--method select_subprompt: no planner checkpoint or release in workdir "
                       f"{c.workdir!r} (looked for {looked}); pass the folder that holds select/, or set "
                       "ckpt.planner")
    raise ValueError(f"--method select_subprompt needs a planner with a step selector (train_all --stages "
                     f"select); {where} has none (model config selector.depth=0)")
  params, prov = {}, {}
  for which, (d, p, meta) in loaded.items():
    if which not in trees:
      continue
    # Fresh weights only where a checkpoint is missing.
    params[which] = (jax.tree.map(np.asarray, p) if p is not None else
                     models.init(jax.random.PRNGKey(c.init_seed), trees=(which,))[which])
    prov[which] = _provenance(params[which], d, meta)
  return models, params, prov


def settings_from_config(c, steps=None, weights=None, gate=None):
  """The planner settings of eval config c; steps / weights / gate (a float, or < 0 = off) override it."""
  from cotdiff_jax import planner as planner_lib
  p = c.planner
  gate = p.gate if gate is None else gate
  return planner_lib.PlannerSettings(
      steps=(steps if steps is not None else p.steps) or None,
      eta=None if p.eta < 0 else float(p.eta),
      weights=tuple(weights) if weights is not None else (tuple(p.weights) or None),
      gate=None if gate < 0 else float(gate), gate_dilate=int(p.gate_dilate))


_ENVS = {}


def _env(c, task: str):
  """One env object per (task, level, env config, views): its compiled physics is reused (a sweep)."""
  from experiments.configs import eval as eval_configs
  key = (task, c.level, c.env.to_json(), tuple(c.model.views))
  if key not in _ENVS:
    _ENVS[key] = eval_configs.make_eval_env(c, task, c.level)
  return _ENVS[key]


def pair_key(task: str, seed) -> str:
  return f'{task}/s{int(seed)}'


def evaluate(c, models, params, tasks, settings, records_dir: str = '', progress: bool = True,
             done: dict | None = None, on_pair=None) -> dict:
  """Every (task, seed): closed-loop episodes -> outcomes, timing, failure tallies; then the summary.

  done: {pair_key: pair} of (task, seed) pairs already evaluated (a resumed run): they are not run again.
  Each pair's episodes depend only on (task, level, seed), so a resumed run ends with the same numbers as
  an uninterrupted one. on_pair(key, pair) is called after each new pair (experiments.evaluate saves
  its partial file there)."""
  from cotdiff_jax import planner as planner_lib
  from cotdiff_jax.eval import records, rollouts, tables
  c.model = models.cfg
  probe = None
  if c.metric_nets and c.method in planner_lib.GENERATIVE:
    from cotdiff_jax.metrics import validate as metric_validate
    probe = metric_validate.load_metric_nets(c.metric_nets)   # checksummed and validated, or raises
  done = dict(done or {})
  push_travel = push_travel_for(c.decode_push_travel, models, c.method)   # one per run, not per task
  for task in tasks:
    todo = [s for s in c.seeds if pair_key(task, s) not in done]
    if not todo:
      continue
    env = _env(c, task)
    loop = planner_lib.make_closed_loop(env, models, c.method, settings, separation=c.decode_separation,
                                        retry_radius=c.decode_retry, push_travel=push_travel)
    for seed in todo:
      arrays, tm = rollouts.run_episodes(loop, params, task, c.level, int(seed), c.episodes, c.batch,
                                         record_images=bool(records_dir and c.record_images) or (
                                             probe is not None),
                                         progress=progress)
      if probe is not None and c.method in planner_lib.GENERATIVE:
        arrays['reach_error'] = rollouts.probe_reach_error(arrays, probe['decode_fn'])
      pair = {'outcome': tables.outcome_of(arrays, task, seed), 'timing': rollouts.timing_summary(tm),
              'failures': records.tally_failures(arrays['failure'], arrays['success'])}
      if records_dir:
        records.save_records(records_dir, records.record_name(c.method, task, c.level, seed), arrays, {
            'method': c.method, 'task': task, 'level': c.level, 'split': rollouts.SPLIT, 'seed': int(seed),
            'episodes': c.episodes, 'views': list(models.cfg.views), 'env_config_hash': env.cfg._key,
            'planner': settings_dict(loop.settings.resolve(models.cfg))})
      done[pair_key(task, seed)] = pair
      if on_pair is not None:
        on_pair(pair_key(task, seed), pair)
  return combine_pairs(done, tasks, c.seeds)


def combine_pairs(done: dict, tasks, seeds) -> dict:
  """The result of evaluate() from its per-(task, seed) pairs, in task-then-seed order."""
  from cotdiff_jax.eval import tables
  keys = [pair_key(t, s) for t in tasks for s in seeds]
  outcomes = [done[k]['outcome'] for k in keys]
  timing = {k: done[k]['timing'] for k in keys}
  failures = {}
  for k in keys:
    for name, v in done[k]['failures'].items():
      failures[name] = failures.get(name, 0) + v
  summary = tables.summarize(outcomes)
  eps = [t['episodes_per_second'] for t in timing.values() if np.isfinite(t['episodes_per_second'])]
  lat = [t['plan_step_seconds_mean'] for t in timing.values() if np.isfinite(t['plan_step_seconds_mean'])]
  return {'summary': summary, 'outcomes': outcomes, 'timing': timing, 'failures': dict(sorted(failures.items())),
          'episodes_per_second': float(np.mean(eps)) if eps else None,
          'plan_step_seconds': float(np.mean(lat)) if lat else None}


def settings_dict(s):
  out = {'steps': s.steps, 'eta': s.eta, 'weights': list(s.weights), 'levels': [list(l) for l in s.levels]}
  if s.gate is not None:   # absent when off, so rows and partial files of ungated runs keep their keys
    out.update(gate=s.gate, gate_dilate=s.gate_dilate)
  return out


def parse_sampler_setting(text: str) -> tuple[int, tuple | None, float | None]:
  """'STEPS:W1,W2[@GATE]' -> (steps, weights, gate); '10:' or '0:' -> (10, None, None) / (0, None, None):
  the model config's steps and weights, no mask gate. '10:1,1@0.3' gates at D's probability 0.3."""
  from cotdiff_jax import planner as planner_lib
  head, _, gate = text.partition('@')
  steps, _, weights = head.partition(':')
  try:
    w = tuple(float(x) for x in weights.split(',')) if weights.strip() else None
    g = float(gate) if gate.strip() else None
    if g is not None and not planner_lib.gate_in_range(g):
      raise ValueError
    return int(steps or 0), w, g
  except ValueError:
    raise ValueError(f"{text!r}: expected 'STEPS:W1,W2' or 'STEPS:W1,W2@GATE' (GATE in [0, 1)), "
                     "e.g. '10:1,2' or '10:1,1@0.3'") from None


def parse_sweep(spec: str):
  """'steps=5,10;weights=1:1,1:2' -> list of (steps, weights) combinations."""
  axes = {'steps': [None], 'weights': [None]}
  for part in filter(None, (p.strip() for p in spec.split(';'))):
    name, _, values = part.partition('=')
    name = name.strip()
    if name == 'steps':
      axes['steps'] = [int(v) for v in values.split(',')]
    elif name == 'weights':
      axes['weights'] = [tuple(float(w) for w in v.split(':')) for v in values.split(',')]
    else:
      raise ValueError(f'sweep axis must be steps or weights, got {name!r}')
  return list(itertools.product(axes['steps'], axes['weights']))
