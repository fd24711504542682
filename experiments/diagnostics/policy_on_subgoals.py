"""How far F's primitive lands from the oracle's when F is given the planner's teacher-forced subgoal
instead of the true next keyframe: it splits a cotdiff failure into "the planner drew the wrong goal"
and "F cannot read the goal the planner drew".

  python -m experiments.diagnostics.policy_on_subgoals --ckpt_dir releases/cpu_tiny_constraints \
      --task family:constraints --episodes 50 --seed 7 [--policy_dir DIR ...] [--json FILE]

Over oracle episodes of the eval split (seed --seed; pick one no table reports when the result steers
a choice), at every step the oracle made: subgoal = E(x_0, x_k, P) (the closed loop's sampler and
keys) and F's primitive decoded as the closed loop decodes it (separation, least push travel), once
from (x_k, subgoal) and once from (x_k, x_{k+1}). Per task and source it prints the median distance of
F's start (pick, push start) and end (place, push end) xy to the oracle's, in metres, and the share
of steps with both within --tol. --policy_dir (repeatable) scores other Fs (each a checkpoint or release
dir) on the same subgoals, instead of --ckpt_dir's.
--split train replays training episodes instead (`generate_data --seed S` wrote train-split episodes 0..N-1
of seed S, so --split train --seed S scores the planner on episodes it was trained on): a planner that
scores well there and badly on the eval split has memorised its data rather than learnt the task.
"""
from __future__ import annotations

import os

from absl import app, flags

from cotdiff_jax import eval as evallib
from experiments import cli

_CONFIG = cli.define_config('eval')
_FLAGS = cli.OracleDiagnosticFlags('family:constraints', 'training workdir or release dir with the planner and F',
                                   episodes_help='eval episodes per task (one batch)')
_POLICY = flags.DEFINE_multi_string('policy_dir', [], 'F from here instead of --ckpt_dir (repeatable)')
_TOL = flags.DEFINE_float('tol', 0.03, 'm: a start or end this close to the oracle\'s counts as right')


def main(argv):
  del argv
  c = _FLAGS.config(_CONFIG.value)
  from experiments.configs import eval as eval_configs
  missing = [d for d in _POLICY.value if not os.path.isdir(d)]
  if missing:
    raise app.UsageError(f'--policy_dir {missing} not a directory: each takes a policy checkpoint '
                         '(<workdir>/policy/ckpt) or a release dir')
  import jax
  import numpy as np
  from cotdiff_jax import planner as planner_lib
  from cotdiff_jax.eval import chains as chainlib
  models, params, prov = cli.load_trained(c, ('planner',) if _POLICY.value else ('planner', 'policy'))
  # Each F with the models its own checkpoint builds: its head config (bins, push frame) decides how its
  # logits decode.
  policies = []
  for d in _POLICY.value or [None]:
    if d is not None:
      c.ckpt.policy = d
      m, p, pv = cli.load_trained(c, ('policy',))
    else:
      m, p, pv = models, params, prov
    policies.append((d or c.workdir, m, p['policy'], pv['policy']))
  settings = evallib.settings_from_config(c)
  generate = chainlib.make_generator(models, settings)
  keys = chainlib.sampler_keys(_FLAGS.seed.value, 0, c.episodes)
  rows = []
  for task in c.tasks:
    env = eval_configs.make_eval_env(c, task, c.level)
    chain = cli.oracle_chains(c, env, task, _FLAGS.split.value, _FLAGS.seed.value)
    gen = generate(params['planner'], chain, keys, 'teacher_forced')
    valid = np.asarray(chain['action_valid']).astype(bool)
    frames = np.asarray(chain['frames'])
    obs, true = frames[:, :-1][valid], frames[:, 1:][valid]
    oracle = np.asarray(chain['actions'])[valid]
    for name, m, pparams, _ in policies:
      loop = planner_lib.make_closed_loop(
          env, m, 'cotdiff', settings, separation=c.decode_separation, retry_radius=c.decode_retry,
          push_travel=evallib.push_travel_for(c.decode_push_travel, m, 'cotdiff'))
      act = jax.jit(lambda pp, obs, goal: loop._decode(loop.models.policy_apply(pp, obs, goal), None, 'policy'))
      for source, goal in (('planner', gen[valid]), ('true', true)):
        row = dict(task=task, policy=name, subgoal=source,
                   **chainlib.endpoint_summary(act(pparams, obs, goal), oracle, _TOL.value))
        rows.append(row)
        print(f"[policy_on_subgoals] {task} F {name} {source:7s}: start {row['start_median']:.3f} m, end "
              f"{row['end_median']:.3f} m (medians), both within {_TOL.value} m {row['both_within_tol']:.1%}, "
              f"n {row['n']}", flush=True)
  if _FLAGS.json.value:
    cli.write_json(_FLAGS.json.value, {**cli.provenance(), 'split': _FLAGS.split.value,
                                       'eval_seed': _FLAGS.seed.value, 'episodes_per_task': c.episodes,
                                       'tol': _TOL.value, 'planner': prov['planner'],
                                       'policies': {n: pv for n, _, _, pv in policies}, 'rows': rows})
    print(f'wrote {_FLAGS.json.value}')


if __name__ == '__main__':
  cli.run(main)
