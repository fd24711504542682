"""Closed-loop evaluation on the benchmark's eval split: success per task / family, Wilson intervals,
clipped actions, subgoal reach error, planner latency, per-episode records.

  python -m experiments.evaluate --task rearrange --episodes 100 --seeds 0,1,2 --json results/eval.json
  python -m experiments.evaluate --task all --method oracle_subgoal --level L2 --records runs/records
  python -m experiments.evaluate --config=experiments/configs/eval.py:gpu --ckpt_dir runs/gpu
  python -m experiments.evaluate --sweep 'steps=5,10,20;weights=1:1,1:2,2:4' --task rearrange --episodes 16

--task: a task, a comma list, a family ('reasoning', 'constraints', 'family:rearrange') or 'all'. --ckpt_dir: a training workdir holding
diffusion/ckpt, policy/ckpt and abstract/ckpt (each optional; missing ones are freshly initialised
and flagged 'fresh' in the output). Runs on CPU by default and on a GPU when JAX sees one.
"""
from __future__ import annotations

import json
import os
import sys
import time

from absl import app, flags

from cotdiff_jax import eval as evallib
from cotdiff_jax.eval import partial
from experiments import cli

_CONFIG = cli.define_config('eval')
_TASK = flags.DEFINE_string('task', None, "task, comma list, family (e.g. family:rearrange, reasoning) or 'all'")
_LEVEL = flags.DEFINE_string('level', None, 'L1, L2, L3-object or L3-combo')
_EPISODES = flags.DEFINE_integer('episodes', None, 'episodes per task and seed')
_SEEDS = flags.DEFINE_string('seeds', None, 'comma list of evaluation seeds')
_METHOD = flags.DEFINE_string('method', None, 'cotdiff | abstract | susie | susie_subprompt | susie_subprompt_plan | oracle_subgoal')
_VIEWS = flags.DEFINE_string('views', None, "'top', 'front' or 'top,front' (planner and policy alike)")
_BATCH = flags.DEFINE_integer('batch', None, 'episodes per vmapped batch')
_CKPT = flags.DEFINE_string('ckpt_dir', None, 'training workdir with <stage>/ckpt subdirs')
_STEPS = flags.DEFINE_integer('ddim_steps', None, 'DDIM steps per subgoal (0 = model config)')
_JSON = flags.DEFINE_string('json', None, 'write the results here')
_RECORDS = flags.DEFINE_string('records', None, 'write per-episode records (npz + json) here')
_SWEEP = flags.DEFINE_string('sweep', None, "e.g. 'steps=5,10,20;weights=1:1,1:2' (cost and success)")
_METRIC_NETS = flags.DEFINE_string('metric_nets', None, 'frozen metric nets dir (position probe for reach error)')
_NO_PROGRESS = flags.DEFINE_bool('no_progress', False, 'no progress bar')
_RESUME = flags.DEFINE_bool('resume', False, 'continue from <json>.partial: (task, seed) pairs done there are not '
                            'run again (an interrupted run, e.g. a device call that timed out)')


def main(argv):
  del argv
  c = _CONFIG.value
  cli.apply_plain_flags(c, {'level': _LEVEL.value, 'episodes': _EPISODES.value, 'method': _METHOD.value,
                            'views': _VIEWS.value, 'batch': _BATCH.value, 'planner.steps': _STEPS.value,
                            'workdir': _CKPT.value, 'metric_nets': _METRIC_NETS.value})
  if _TASK.value:
    c.tasks = evallib.parse_tasks(_TASK.value, c.level)
  if _SEEDS.value:
    c.seeds = tuple(int(s) for s in _SEEDS.value.split(','))
  from experiments.configs import eval as eval_configs
  eval_configs.validate(c)
  if _CKPT.value and not os.path.isdir(_CKPT.value):
    # Without this a mistyped or not-yet-written path evaluated fresh weights behind a warning.
    raise app.UsageError(f'--ckpt_dir {_CKPT.value!r} is not a directory')
  if _RESUME.value and (_SWEEP.value or not _JSON.value):
    raise app.UsageError('--resume continues a plain evaluation from <json>.partial: it needs --json and '
                         'no --sweep')
  if _RESUME.value and partial.finished_without_partial(_JSON.value):
    raise app.UsageError(f'--resume: {_JSON.value} is a finished evaluation (no {partial.partial_path(_JSON.value)} '
                         'to continue); evaluate the other pairs into another --json and join them with '
                         'experiments.merge_evals, or drop --resume to run it all again')
  from cotdiff_jax import planner as planner_lib
  needed = planner_lib.NEEDS[c.method]
  models, params, prov = evallib.load_everything(c, needed)
  fresh = [w for w in needed if prov[w]['source'] == 'fresh']
  if fresh:
    print(f'WARNING: {c.method} uses freshly initialised {fresh} weights '
          '(no checkpoint found): the numbers measure the machinery, not a trained model.', file=sys.stderr)
  from cotdiff_jax.eval import tables
  base = {**cli.provenance(), 'preset': c.preset, 'method': c.method, 'level': c.level, 'split': 'eval',
          'benchmark_version': c.env.version, 'tasks': list(c.tasks),
          'eval_seeds': list(c.seeds), 'episodes_per_task_seed': c.episodes, 'batch': c.batch,
          'views': list(models.cfg.views), 'compute_dtype': models.cfg.dtype,
          'decode_separation': c.decode_separation, 'decode_retry': c.decode_retry,
          'decode_push_travel': evallib.push_travel_for(c.decode_push_travel, models, c.method),
          'decode_push_travel_auto': bool(c.decode_push_travel < 0),
          'models': {w: prov[w] for w in needed},
          'train_seeds': {w: {'seed': prov[w].get('train_seed'), 'data_seed': (prov[w].get('data') or {}).get('seed')}
                          if prov[w]['source'] != 'fresh' else 'n/a (fresh weights)' for w in needed},
          'reach_error_note': ('object positions after the step vs. the simulated subgoal (m)'
                               if c.method == 'oracle_subgoal' else
                               f'object positions after the step vs. those the probe reads in the subgoal '
                               f'(m); probe {c.metric_nets}' if c.metric_nets and c.method in planner_lib.GENERATIVE
                               else 'n/a' if c.method == 'abstract' else
                               'n/a: pass --metric_nets (experiments.train_metric_nets output) for the probe')}
  if _SWEEP.value:
    rows = []
    for steps, weights in evallib.parse_sweep(_SWEEP.value):
      s = evallib.settings_from_config(c, steps, weights)
      t0 = time.time()
      r = evallib.evaluate(c, models, params, c.tasks, s, progress=not _NO_PROGRESS.value)
      row = {'planner': evallib.settings_dict(s.resolve(models.cfg)), 'plan_step_seconds': r['plan_step_seconds'],
             'episodes_per_second': r['episodes_per_second'],
             'success': r['summary']['families']['overall']['mean'], 'wall_seconds': time.time() - t0}
      rows.append(row)
      f3 = lambda x: 'n/a' if x is None else f'{x:.3f}'
      print(f"steps={row['planner']['steps']:3d} weights={row['planner']['weights']}: "
            f"{f3(row['plan_step_seconds'])} s/plan step (batch {c.batch}), "
            f"{f3(row['episodes_per_second'])} episodes/s, success {100 * row['success']:.1f}%", flush=True)
    out = dict(base, sweep=rows)
  else:
    s = evallib.settings_from_config(c)
    planner = evallib.settings_dict(s.resolve(models.cfg))
    done, on_pair = {}, None
    if _JSON.value:
      part, key = partial.partial_path(_JSON.value), partial.run_key(base, planner)
      if _RESUME.value and os.path.exists(part):
        done = partial.load(part, key)
        print(f'--resume: {len(done)} (task, seed) pairs already done in {part}', flush=True)
      elif os.path.exists(part):
        print(f'note: starting afresh over {part} (pass --resume to continue it)', flush=True)

      def on_pair(k, pair):
        done[k] = dict(pair, device=base['device'])   # a resumed run may run on another machine
        partial.save(part, key, done)
    r = evallib.evaluate(c, models, params, c.tasks, s, records_dir=_RECORDS.value or c.records_dir,
                 progress=not _NO_PROGRESS.value, done=done, on_pair=on_pair)
    out = dict(base, planner=planner, **r)
    if done:
      out['pair_devices'] = partial.devices_of(done, [evallib.pair_key(t, x) for t in c.tasks for x in c.seeds])
      if set(out['pair_devices']) != {base['device']}:
        print(f"note: the (task, seed) pairs ran on {out['pair_devices']}; 'device' is this process's",
              flush=True)
    print(tables.markdown({c.method: r['summary']}))
    print(f"failures: {r['failures']}")
    for line in tables.milestone_lines(r['summary']):
      print(line)
    print(f"planner latency {r['plan_step_seconds']} s per plan step (batch {c.batch}); "
          f"{r['episodes_per_second']} episodes/s on {' + '.join(out.get('pair_devices') or [base['device']])}")
  if _JSON.value:
    cli.write_json(_JSON.value, json.loads(json.dumps(out, default=float)))
    part = partial.partial_path(_JSON.value)
    # done is what the partial file holds: what it was resumed from and every pair this run saved to it
    others = [] if _SWEEP.value else partial.pairs_outside(done, c.tasks, c.seeds)
    if others:
      print(f'note: kept {part}: it also holds {others}, which this run did not evaluate '
            '(`experiments.merge_evals` of it makes their JSON; --resume with them continues it)', flush=True)
    elif os.path.exists(part):
      os.remove(part)
    print(f'wrote {_JSON.value}')


if __name__ == '__main__':
  cli.run(main)
