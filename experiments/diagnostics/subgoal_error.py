"""Pixel error of teacher-forced subgoals against the true next keyframe, beside copying the current frame,
for several sampler settings. Needs no metric nets, so it serves any resolution (the frozen metric nets
exist only at 32x64).

  python -m experiments.diagnostics.subgoal_error --config=experiments/configs/eval.py:gpu \
      --ckpt_dir releases/gpu_h100 --task rearrange --episodes 16 --settings 10:1,2 --settings 10:1,1

Per setting (DDIM steps : guidance weights) and task it prints, over the steps the oracle made:
  mse        mean squared error in [-1, 1] units, generated against true x_{k+1};
  copy_mse   the same for x_k itself (a planner that draws no change scores this);
  change_mse the error on the pixels that the true step changed: the rollout's change_mask, the pixels
             showing a moved object in x_k or x_{k+1}, from object ids (the mask stage 1 learns);
  still_mse  the error on all other pixels (what a planner that invents objects pays).
A planner that helps F has mse below copy_mse, and change_mse well below copy's change error.
--method susie scores the SuSIE-style planner (the dir's SuSIE-trained stage when it has one, alignment
tokens dropped), as experiments.fidelity does.
With a mask gate (@GATE) it also gives gate_fraction, the share of pixels the gate lets E draw on, and
gate_recall, the share of the changed pixels inside the gate.
"""
from __future__ import annotations

import functools

from absl import app, flags

from cotdiff_jax import eval as evallib
from experiments import cli

_CONFIG = cli.define_config('eval')
_TASK = flags.DEFINE_string('task', 'rearrange', "task, comma list, family or 'all'")
_EPISODES = flags.DEFINE_integer('episodes', 16, 'eval episodes per task (one batch)')
_SEED = flags.DEFINE_integer('seed', 0, 'evaluation seed (eval split)')
_CKPT = flags.DEFINE_string('ckpt_dir', None, 'training workdir or release dir with a diffusion stage')
_SETTINGS = flags.DEFINE_multi_string('settings', ['0:'], "'STEPS:W1,W2[@GATE]' (0 / empty = the model "
                                      "config's; @GATE: the mask gate at D's probability GATE)")
_JSON = flags.DEFINE_string('json', None, 'write the rows here')
_METHOD = flags.DEFINE_enum('method', 'cotdiff', ['cotdiff', 'susie'], 'with or without the alignment tokens')

def parse_setting(text: str) -> tuple[int, tuple | None, float | None]:
  try:
    return evallib.parse_sampler_setting(text)
  except ValueError as e:
    raise app.UsageError(f'--settings: {e}') from None


def main(argv):
  del argv
  c = cli.diagnostic_config(_CONFIG.value, _TASK.value, _EPISODES.value, _CKPT.value)
  c.method = _METHOD.value   # susie: the dir's SuSIE-trained stage when it has one (eval._ckpt_dir)
  from experiments.configs import eval as eval_configs
  settings_list = [parse_setting(s) for s in _SETTINGS.value]
  if _METHOD.value == 'susie' and any(gate is not None for _, _, gate in settings_list):
    raise app.UsageError('--method susie has no alignment module, so no mask gate: drop @GATE from --settings')
  import jax
  import numpy as np
  from cotdiff_jax.eval import chains as chainlib
  from cotdiff_jax.metrics import pixels
  models, params, prov = cli.load_trained(c, ('planner',))
  chains = {}
  for task in c.tasks:
    chains[task] = cli.oracle_chains(c, eval_configs.make_eval_env(c, task, c.level), task, 'eval', _SEED.value)
  keys = chainlib.sampler_keys(_SEED.value, 0, c.episodes)
  from cotdiff_jax import models as models_lib, planner as planner_lib

  context = jax.jit(models.episode_context)

  @functools.partial(jax.jit, static_argnums=(4, 5))
  def gate_at(pp, x0, xk, ctx, threshold, dilate):
    z_align = models.condition(pp, x0, xk, None, ctx).z_align
    return planner_lib.gate_mask(models, pp, z_align, xk.shape[2:4], threshold, dilate)

  def teacher_forced_gate(pp, chain, s):
    """bool [B, N, V, H, W]: the gate at every step k, from the true x_k (as the teacher-forced subgoals)."""
    frames = np.asarray(chain['frames'])
    ctx = context(pp, frames[:, 0], models_lib.Prompt.from_batch(chain))
    return np.stack([np.asarray(gate_at(pp, frames[:, 0], frames[:, k], ctx, s.gate, s.gate_dilate))
                     for k in range(frames.shape[1] - 1)], 1)
  rows = []
  for steps, weights, gate in settings_list:
    settings = evallib.settings_from_config(c, steps=steps, weights=weights,
                                            gate=-1.0 if gate is None else gate)
    resolved = settings.resolve(models.cfg)
    generate = chainlib.make_generator(models, settings, use_align=_METHOD.value == 'cotdiff')
    for task, chain in chains.items():
      gen, true = chainlib.pairs(generate(params['planner'], chain, keys, 'teacher_forced'), chain)
      prev, _ = chainlib.pairs(np.asarray(chain['frames'])[:, :-1], chain)   # x_k of the same steps
      mask, _ = chainlib.pairs(np.asarray(chain['change_mask']), chain)
      row = dict(task=task, steps=resolved.steps, weights=list(resolved.weights), gate=resolved.gate,
                 **pixels.subgoal_pixel_errors(gen, true, prev, mask))
      if resolved.gate is not None:
        gate, _ = chainlib.pairs(teacher_forced_gate(params['planner'], chain, resolved), chain)
        row.update(gate_dilate=resolved.gate_dilate, **pixels.gate_coverage(gate, mask))
      rows.append(row)
      gated = (f", gate on {row['gate_fraction']:.1%} of pixels holding {row['gate_recall']:.1%} of the changed"
               if row['gate'] is not None else '')
      print(f"[subgoal_error] {task} steps {row['steps']} weights {row['weights']} gate {row['gate']}: mse {row['mse']:.4f} "
            f"(copy {row['copy_mse']:.4f}), changed pixels {row['change_mse']:.4f} (copy "
            f"{row['copy_change_mse']:.4f}), still pixels {row['still_mse']:.4f}, "
            f"{row['changed_fraction']:.1%} changed, n {row['n']}{gated}", flush=True)
  if _JSON.value:
    cli.write_json(_JSON.value, {**cli.provenance(), 'method': _METHOD.value, 'eval_seed': _SEED.value,
                                 'episodes_per_task': c.episodes, 'model': prov['planner'], 'rows': rows})
    print(f'wrote {_JSON.value}')


if __name__ == '__main__':
  cli.run(main)
