"""One command, CPU only, tiny preset: data -> stage 1 -> stage 2 -> policy (+ abstract baseline) ->
closed-loop evaluation -> a small report with a subgoal-chain figure.

  python -m experiments.quickstart [--out quickstart] [--steps 300] [--episodes 64] [--eval_episodes 16]
  python -m experiments.quickstart --small   # CI check (~3 min): data -> policy -> oracle_subgoal only

It calls the same library functions as the individual commands (printed as it goes), in one process so
compiled functions are shared. Writes everything under --out:
  data/rearrange_train, data/rearrange_eval   experiments.generate_data datasets (train / eval split)
  runs/{align,diffusion,policy,abstract}/      checkpoints and logs of each stage
  eval/<method>.json, eval/records/            experiments.evaluate outputs (docs/evaluation.md)
  subgoal_chain.png                            top view: observations (upper row) and subgoals (lower)
  report.md, quickstart.json                   the numbers, with what they mean
"""
from __future__ import annotations

import json
import os
import time

import numpy as np
from absl import flags

from experiments import cli

_OUT = flags.DEFINE_string('out', 'quickstart', 'output directory')
_STEPS = flags.DEFINE_integer('steps', None, 'training steps per stage (default: the tiny preset)')
_EPISODES = flags.DEFINE_integer('episodes', 64, 'training episodes')
_EVAL_EPISODES = flags.DEFINE_integer('eval_episodes', 16, 'closed-loop evaluation episodes per method')
_SMALL = flags.DEFINE_bool('small', False, 'only what the policy-learning check needs: train data, the '
                           'policy and the oracle_subgoal evaluation (tests/test_quickstart.py)')
_TASK = 'rearrange'


def _say(msg):
  print(f'[quickstart {time.strftime("%H:%M:%S")}] {msg}', flush=True)


def make_data(out: str, split: str, episodes: int, seed: int, height: int, width: int) -> str:
  """experiments.generate_data in a child process (its flags would clash with these)."""
  import subprocess
  import sys
  d = os.path.join(out, 'data', f'{_TASK}_{split}')
  batch = min(16, episodes)
  cmd = [sys.executable, '-m', 'experiments.generate_data', '--task', _TASK, '--split', split,
         '--episodes', str(episodes), '--seed', str(seed), '--out', d, f'--config.env.height={height}',
         f'--config.env.width={width}', f'--config.batch_size={batch}']
  _say(' '.join(['python'] + cmd[1:]))
  subprocess.run(cmd, check=True, env=dict(os.environ, JAX_COMPILATION_CACHE_DIR=_cache_dir(out)))
  return d


def _cache_dir(out: str) -> str:
  # Persistent compilation cache: the eval-split data run and later stages reuse earlier compiles.
  return os.path.abspath(os.path.join(out, '.jax_cache'))


def train_config(out: str, train_dir: str, steps: int | None):
  from experiments.configs import train as train_cfg
  c = train_cfg.get_config('tiny')
  c.workdir = os.path.join(out, 'runs')
  c.data.source = 'dataset'
  c.data.dirs = (train_dir,)
  if steps:
    c.steps = steps
  return c


def mask_iou_check(c, eval_dir: str) -> dict:
  """Stage-1 mask IoU on eval-split transitions (patch level, pooled over transitions) against two
  baselines: the all-zero predictor and 'the same objects move as in the last step'."""
  import jax
  import jax.numpy as jnp

  from cotdiff_jax import models as models_lib
  from cotdiff_jax.nn import vision
  from cotdiff_jax.train import checkpoint
  from envs import dataset, rollout
  from experiments.configs import train as train_cfg
  params, meta = checkpoint.load_params(train_cfg.stage_dirs(c, 'align')[0])
  models = models_lib.make_models(train_cfg.resolve(c))
  _, ch = dataset.load(eval_dir)
  patch = models.cfg.vision.patch
  n, steps = ch['actions'].shape[:2]
  pred_fn = jax.jit(lambda p, x0, xi, pr: models.mask_logits(p, models.align_apply(p, x0, xi, pr)) > 0)
  inter = {'stage1': 0, 'all_zero': 0, 'same_as_last': 0}
  union = dict.fromkeys(inter, 0)
  for i in range(steps):
    valid = ch['action_valid'][:, i]
    if not valid.any():
      continue
    prompt = models_lib.Prompt.from_batch(ch)
    pred = np.asarray(pred_fn(params, ch['frames'][:, 0], ch['frames'][:, i], prompt))
    truth = np.asarray(vision.patch_change_target(jnp.asarray(ch['change_mask'][:, i]), patch)) > 0.5
    if i:
      last = jax.vmap(rollout.change_mask)(ch['frame_ids'][:, i], ch['frame_ids'][:, i + 1],
                                           ch['moved'][:, i - 1])
      same = np.asarray(vision.patch_change_target(last, patch)) > 0.5
    else:
      same = np.zeros_like(truth)
    for name, p in (('stage1', pred), ('all_zero', np.zeros_like(truth)), ('same_as_last', same)):
      inter[name] += int((p & truth)[valid].sum())
      union[name] += int((p | truth)[valid].sum())
  return {k: inter[k] / max(union[k], 1) for k in inter} | {'stage1_step': meta.get('step'),
                                                            'transitions': int(ch['action_valid'].sum())}


def chain_png(path: str, arrays: dict, episode: int = 0, view: int = 0, scale: int = 3):
  from envs.tabletop import render
  steps = int(arrays['steps'][episode])
  obs = arrays['observations'][episode, :steps + 1, view]
  sub = arrays['subgoals'][episode, :steps, view]
  blank = np.full_like(obs[0], 255)
  top = np.concatenate([np.pad(o, ((2, 2), (2, 2), (0, 0)), constant_values=255) for o in obs], 1)
  bottom = np.concatenate([np.pad(o, ((2, 2), (2, 2), (0, 0)), constant_values=255)
                           for o in [blank] + list(sub)], 1)
  img = np.concatenate([top, bottom], 0)
  img = np.repeat(np.repeat(img, scale, 0), scale, 1)
  render.write_png(path, img)


def run_eval(out: str, c, method: str, episodes: int) -> tuple[dict, dict]:
  from cotdiff_jax import eval as evallib
  from cotdiff_jax.eval import records
  from experiments.configs import eval as eval_configs
  e = eval_configs.get_config('tiny')
  e.workdir = c.workdir
  e.method, e.tasks, e.episodes, e.seeds, e.batch = method, (_TASK,), episodes, (0,), min(8, episodes)
  rec_dir = os.path.join(out, 'eval', 'records')
  _say(f'python -m experiments.evaluate --method {method} --task {_TASK} --episodes {episodes} --seeds 0 '
       f'--batch {e.batch} --ckpt_dir {c.workdir} --records {rec_dir} --json {out}/eval/{method}.json')
  from cotdiff_jax import planner as planner_lib
  models, params, prov = evallib.load_everything(e, planner_lib.NEEDS[method])
  r = evallib.evaluate(e, models, params, e.tasks, evallib.settings_from_config(e), records_dir=rec_dir)
  r['models'] = prov
  cli.write_json(os.path.join(out, 'eval', f'{method}.json'), json.loads(json.dumps(r, default=float)))
  arrays, _ = records.load_records(rec_dir, records.record_name(method, _TASK, 'L1', 0))
  return r, arrays


def main(argv):
  del argv
  t_start = time.time()
  out = _OUT.value
  os.makedirs(out, exist_ok=True)
  import jax
  jax.config.update('jax_compilation_cache_dir', _cache_dir(out))
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)
  from cotdiff_jax.train import loop
  from experiments.configs import train as train_cfg
  probe = train_cfg.get_config('tiny')
  h, w = probe.model.height, probe.model.width
  train_dir = make_data(out, 'train', _EPISODES.value, 0, h, w)
  if _SMALL.value:
    return small(out, train_dir, t_start)
  eval_dir = make_data(out, 'eval', 16, 0, h, w)
  c = train_config(out, train_dir, _STEPS.value)
  results = {'steps_per_stage': c.steps, 'train_episodes': _EPISODES.value}
  for stage in ('align', 'diffusion', 'policy'):
    _say(f'python -m experiments.{ {"align": "pretrain_align", "diffusion": "finetune_diffusion", "policy": "train_policy"}[stage]} '
         f'--config.workdir={c.workdir} --config.data.source=dataset --config.steps={c.steps}')
    r = loop.run_stage(c, stage, command=f'experiments.quickstart ({stage})')
    results[f'{stage}_summary'] = r.summary
  _, ca = train_cfg.pipeline_stage(c, 'abstract')
  _say(f'python -m experiments.train_policy --config.policy.head=abstract --config.ckpt.dir={ca.ckpt.dir}')
  results['abstract_summary'] = loop.run_stage(ca, 'policy', command='experiments.quickstart (abstract)').summary

  _say('stage-1 mask IoU on eval-split transitions')
  results['mask_iou'] = mask_iou_check(c, eval_dir)
  evals = {}
  for method in ('oracle_subgoal', 'cotdiff', 'abstract'):
    r, arrays = run_eval(out, c, method, _EVAL_EPISODES.value)
    evals[method] = _eval_summary(r, arrays)
    if method == 'cotdiff':
      chain_png(os.path.join(out, 'subgoal_chain.png'), arrays)
  results['eval'] = evals
  results['wall_seconds'] = time.time() - t_start
  cli.write_json(os.path.join(out, 'quickstart.json'), results)
  write_report(out, results)
  _say(f'done in {results["wall_seconds"] / 60:.1f} min. Read {out}/report.md')
  print(open(os.path.join(out, 'report.md')).read())


def _eval_summary(r: dict, arrays: dict) -> dict:
  fam = r['summary']['families']['overall']
  e = {'success': fam['mean'], 'wilson_low': fam['wilson_low'], 'wilson_high': fam['wilson_high'],
       'episodes': fam['episodes'], 'clipped_fraction': fam['clipped_fraction'],
       'reach_error': fam['reach_error'], 'failures': r['failures'], 'plan_step_seconds': r['plan_step_seconds']}
  if 'num_dragged' in arrays:
    one = arrays['num_dragged'] == 1
    e['one_object_episodes'] = int(one.sum())
    e['one_object_success'] = float(arrays['success'][one].mean()) if one.any() else None
  return e


def small(out: str, train_dir: str, t_start: float):
  """The policy half of the learning check: F trained on oracle data, evaluated with true subgoals."""
  from cotdiff_jax.train import loop
  c = train_config(out, train_dir, _STEPS.value)
  results = {'small': True, 'steps_per_stage': c.steps, 'train_episodes': _EPISODES.value}
  _say(f'python -m experiments.train_policy --config.workdir={c.workdir} --config.data.source=dataset')
  results['policy_summary'] = loop.run_stage(c, 'policy', command='experiments.quickstart --small').summary
  r, arrays = run_eval(out, c, 'oracle_subgoal', _EVAL_EPISODES.value)
  results['eval'] = {'oracle_subgoal': _eval_summary(r, arrays)}
  results['wall_seconds'] = time.time() - t_start
  cli.write_json(os.path.join(out, 'quickstart.json'), results)
  e = results['eval']['oracle_subgoal']
  _say(f'done in {results["wall_seconds"] / 60:.1f} min: oracle_subgoal success {e["success"]:.2f}, '
       f'one-object {e["one_object_success"]} of {e["one_object_episodes"]}. {out}/quickstart.json')


def write_report(out: str, r: dict):
  m = r['mask_iou']
  lines = [
      '# Quickstart report (tiny preset, CPU)', '',
      f'Training: {r["train_episodes"]} oracle episodes of `{_TASK}` (train split), {r["steps_per_stage"]} '
      'steps per stage. Evaluation: eval-split episodes only.', '',
      '## Stage 1 (alignment S + mask head D): does it know what will move?',
      f'Patch-level IoU of the predicted change mask on {m["transitions"]} eval transitions: '
      f'**{m["stage1"]:.3f}**, against {m["all_zero"]:.3f} for predicting no change and '
      f'{m["same_as_last"]:.3f} for "the objects that moved last step move again". Above both = S has '
      'learnt from the prompt and the frames which object the next step moves.', '',
      '## Closed loop (success on eval episodes, Wilson 95% interval)', '',
      '| method | success | 1-object episodes | clipped | reach err (m) | s / plan step |', '|---|---|---|---|---|---|']
  for name, e in r['eval'].items():
    one = (f'{100 * e["one_object_success"]:.0f}% of {e["one_object_episodes"]}'
           if e.get('one_object_success') is not None else 'n/a')
    reach = f'{e["reach_error"]:.3f}' if e['reach_error'] is not None else 'n/a'
    clip = f'{100 * e["clipped_fraction"]:.1f}%' if e['clipped_fraction'] is not None else 'n/a'
    lines.append(f'| {name} | {100 * e["success"]:.0f}% [{100 * e["wilson_low"]:.0f}, '
                 f'{100 * e["wilson_high"]:.0f}] of {e["episodes"]} | {one} | {clip} | {reach} | '
                 f'{e["plan_step_seconds"]:.3f} |')
  lines += [
      '', 'oracle_subgoal: the policy F given the true next keyframe (the upper bound of any planner); '
      'its one-object success shows F has learnt to act on subgoal images. cotdiff: the diffusion planner '
      'imagines each subgoal; with the tiny preset and minutes of training, expect it far below the '
      'oracle. abstract: the VIMA-style baseline without subgoal images.', '',
      '![subgoal chain](subgoal_chain.png)', '',
      'subgoal_chain.png: upper row the observations x_0 .. x_T of cotdiff eval episode 0 (top view), '
      'lower row the subgoal the planner generated before each step.', '',
      f'Everything: `{out}/` (data/, runs/ with checkpoints and logs, eval/ with JSON and per-episode '
      'records, quickstart.json). Full-size runs: docs/evaluation.md.']
  with open(os.path.join(out, 'report.md'), 'w') as f:
    f.write('\n'.join(lines) + '\n')


if __name__ == '__main__':
  cli.run(main)
