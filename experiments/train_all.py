"""Every training stage in one process, sharing one data source (its rollouts compile once):

  python -m experiments.train_all [--config=experiments/configs/train.py:gpu] [--stages policy,align,diffusion,abstract]
      [--stage_steps policy=3000,align=1500,diffusion=6000,abstract=3000] [--minutes 9] [--resume]
      [--export DIR]

The same loop as experiments.train_policy / pretrain_align / finetune_diffusion (one checkpoint dir per
stage under <workdir>: policy/, align/, diffusion/, abstract/), run in the order given. --minutes is a
wall-clock budget for the whole command: when it runs out, the current stage saves a checkpoint at its
step and the command stops; the same command with --resume continues every stage exactly where it was
(machines that are lent for minutes at a time). A stage already at its step count is skipped. A stage
that needs an earlier one (diffusion needs align) is not started until that one has finished.
--export writes a parameters-only release of every finished stage to DIR/<stage> (experiments.export),
each as soon as its stage is done.
"""
from __future__ import annotations

import os
import time

from absl import flags

from experiments import cli
from experiments.configs import train as train_cfg


_CONFIG = cli.define_config('train')
_STAGES = flags.DEFINE_list('stages', ['policy', 'align', 'diffusion', 'abstract'],
                            f'stages in order, of {train_cfg.PIPELINE_STAGES}')
_STAGE_STEPS = flags.DEFINE_string('stage_steps', '', "per-stage steps, e.g. 'policy=3000,diffusion=6000' "
                                   '(default: config.steps for each)')
_MINUTES = flags.DEFINE_float('minutes', 0.0, 'wall-clock budget of the command (0 = none)')
_RESUME = flags.DEFINE_bool('resume', False, 'continue every stage from its latest checkpoint')
_EXPORT = flags.DEFINE_string('export', '', 'write releases of finished stages to DIR/<stage>')
_PROGRESS = flags.DEFINE_bool('progress', True, 'tqdm progress bars (--noprogress for log files)')
_EXPORT_DTYPE = flags.DEFINE_enum('export_dtype', 'bfloat16', ['bfloat16', 'float32'], 'release dtype')


def parse_stage_steps(spec: str, stages) -> dict:
  out = {}
  for part in filter(None, (p.strip() for p in spec.split(','))):
    name, _, value = part.partition('=')
    if name not in train_cfg.PIPELINE_STAGES or not value.isdigit() or int(value) < 1:
      raise ValueError(f"--stage_steps: {part!r} is invalid; allowed: <stage>=<steps >= 1>, stage in {train_cfg.PIPELINE_STAGES}")
    out[name] = int(value)
  unknown = [s for s in stages if s not in train_cfg.PIPELINE_STAGES]
  if unknown:
    raise ValueError(f'--stages: {unknown} unknown; allowed: {train_cfg.PIPELINE_STAGES}')
  return out


def write_oracle_stats(c, source) -> None:
  """<workdir>/oracle_stats.json: the oracle outcomes of every training episode generated on device,
  per task, merged with earlier runs of this workdir (per refresh, so a resumed run does not count twice)."""
  stats = getattr(source, 'oracle_stats', None)
  if not stats:
    return
  import json
  from envs import rollout
  path = os.path.join(c.workdir, 'oracle_stats.json')
  old = json.load(open(path)).get('per_refresh', {}) if os.path.exists(path) else {}
  per_refresh = {**old, **{str(r): v for r, v in stats.items()}}
  tasks = sorted({t for v in per_refresh.values() for t in v})
  merged = {t: rollout.merge_oracle_stats([v[t] for v in per_refresh.values() if t in v]) for t in tasks}
  os.makedirs(c.workdir, exist_ok=True)
  cli.write_json(path, {'split': 'train', 'level': c.data.level, 'seed': c.data.seed,
                        'episodes_per_refresh': c.data.episodes_per_refresh, **cli.provenance(),
                        'per_task': merged, 'per_refresh': per_refresh})
  for t in tasks:
    m = merged[t]
    print(f"[train_all] oracle {t}: {m['oracle_successes']}/{m['episodes']} ({100 * m['oracle_success_rate']:.1f}%), "
          f"failures {m['failures']}, unsettled keyframes {m['unsettled_keyframes']}/{m['keyframes']}", flush=True)


def run_pipeline(plan, source, *, resume=False, deadline=None, export_dir='', export_dtype='bfloat16',
                 progress=True, command='') -> dict:
  """Runs the (name, loop stage, config) plan in order; {name: finished}. A finished stage is exported to
  export_dir/<name> right away, not after the whole run: a lent machine that is taken back, or a call's
  timeout during a later stage's compile, must not lose the stages already done (session 9 lost F so)."""
  from cotdiff_jax.train import checkpoint, loop

  def export(name, stage, s):
    if not export_dir:
      return
    from cotdiff_jax.train import release
    out = os.path.join(export_dir, name)
    m = release.export(train_cfg.stage_dirs(s, stage)[0], out, export_dtype, 'ema')
    print(f'[train_all] release {name}: step {m["steps"]}, {m["num_params"]} params -> {out}', flush=True)

  finished = {}
  for name, stage, s in plan:
    ckpt_dir = train_cfg.stage_dirs(s, stage)[0]
    latest = checkpoint.latest_step(ckpt_dir) if os.path.isdir(ckpt_dir) else None
    if latest is not None and latest >= s.steps:
      print(f'[train_all] {name}: already at step {latest}/{s.steps}, skipped', flush=True)
      finished[name] = True
      export(name, stage, s)
      continue
    if name == 'diffusion' and 'align' in finished and not finished['align']:
      print('[train_all] diffusion waits for align to finish', flush=True)
      finished[name] = False
      continue
    if deadline is not None and time.time() > deadline:
      finished[name] = False
      continue
    print(f'[train_all] {name}: {s.steps} steps, workdir {s.workdir}', flush=True)
    hooks = loop.grid_hooks(s) if stage == 'diffusion' else None
    r = loop.run_stage(s, stage, resume=resume or latest is not None, source=source,
                       command=command + f'  # stage {name}', make_hooks=hooks,
                       deadline=deadline, progress=progress)
    finished[name] = r.finished
    if not r.finished:
      break
    export(name, stage, s)
  return finished


def main(argv):
  del argv
  t0 = time.time()
  deadline = t0 + 60.0 * _MINUTES.value if _MINUTES.value > 0 else None
  from cotdiff_jax.train import sharding
  sharding.maybe_initialize_distributed()
  c = _CONFIG.value
  steps = parse_stage_steps(_STAGE_STEPS.value, _STAGES.value)
  plan = [(name, *train_cfg.pipeline_stage(c, name, steps.get(name))) for name in _STAGES.value]
  for name, stage, s in plan:
    train_cfg.validate(s, stage)
  from cotdiff_jax.train import source as source_lib
  gb = sharding.global_batch_size(c.per_device_batch, sharding.make_mesh())
  source = source_lib.make_source(c, gb)
  finished = run_pipeline(plan, source, resume=_RESUME.value, deadline=deadline, export_dir=_EXPORT.value,
                          export_dtype=_EXPORT_DTYPE.value, progress=_PROGRESS.value, command=cli.command_line())
  write_oracle_stats(c, source)
  todo = [n for n, _, _ in plan if not finished.get(n)]
  print(f'[train_all] {time.time() - t0:.0f} s; finished: {[n for n in finished if finished[n]]}; '
        + (f'to do (run again with --resume): {todo}' if todo else 'all stages done'), flush=True)


if __name__ == '__main__':
  cli.run(main)
