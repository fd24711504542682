"""Does S know which object the step moves? The mask predictor D (reading S's z_align = S(x_0, x_k, P))
against the step's true change, at patch level, over oracle episodes: one row per task with D's patch
IoU, recall (the share of truly changed patches D marks) and precision.

  python -m experiments.diagnostics.mask_iou --ckpt_dir releases/cpu_tiny_reasoning \
      --task family:reasoning --episodes 50 --seed 7 [--split train] [--json FILE]

--ckpt_dir is a planner checkpoint or release (S and D live in the planner's tree). With --split train
--seed S the episodes are those `generate_data --seed S` wrote, so a planner's S can be scored on the
data it was trained on and on the eval split side by side.
"""
from __future__ import annotations

from experiments import cli

_CONFIG = cli.define_config('eval')
_FLAGS = cli.OracleDiagnosticFlags('family:reasoning', 'training workdir or release dir with a diffusion stage')


def main(argv):
  del argv
  c = _FLAGS.config(_CONFIG.value)
  import jax
  import numpy as np
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.metrics import pixels
  from cotdiff_jax.nn import vision
  models, params, prov = cli.load_trained(c, ('planner',))
  pp = params['planner']
  patch = models.cfg.vision.patch
  predict = jax.jit(lambda p, x0, xi, pr: models.mask_logits(p, models.align_apply(p, x0, xi, pr)) > 0)
  targets = jax.jit(lambda m: vision.patch_change_target(m, patch) > 0.5)
  rows = []
  for task in c.tasks:
    chain = _FLAGS.oracle_chain(c, task)
    prompt = models_lib.Prompt.from_batch(chain)
    frames, valid = chain['frames'], np.asarray(chain['action_valid']).astype(bool)
    pred, truth = [], []
    for k in range(valid.shape[1]):
      if valid[:, k].any():
        pred.append(np.asarray(predict(pp, frames[:, 0], frames[:, k], prompt))[valid[:, k]])
        truth.append(np.asarray(targets(chain['change_mask'][:, k]))[valid[:, k]])
    row = dict(task=task, **pixels.patch_mask_scores(np.concatenate(pred), np.concatenate(truth)))
    rows.append(row)
    print(f"[mask_iou] {task}: IoU {row['iou']:.3f}, recall {row['recall']:.3f}, precision "
          f"{row['precision']:.3f}, patches marked {row['pred_fraction']:.3f} (true {row['true_fraction']:.3f}), "
          f"steps {row['n']}", flush=True)
    _FLAGS.write_rows(c, rows, prov)


if __name__ == '__main__':
  cli.run(main)
