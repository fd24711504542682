"""Does the step selector name the oracle's next step? Its sub-prompt (from S(x_0, x_k, P) at every
keyframe k of oracle episodes) against the one the oracle's plan gives there: one row per task with the
share of whole sub-prompts right (what E is shown), of words right and of bank slots right at image
tokens, over the steps the oracle made. Closed-loop frames drift from oracle keyframes; this is the
selector's accuracy where its inputs are the benchmark's own.

  python -m experiments.diagnostics.selector_accuracy --ckpt_dir runs/rsn_select_release \
      --task family:reasoning --episodes 100 --seed 7 [--split train] [--json FILE]

--ckpt_dir is a planner checkpoint or release with a step selector (train_all --stages select).
"""
from __future__ import annotations

from absl import flags

from experiments import cli

_CONFIG = cli.define_config('eval')
_TASK = flags.DEFINE_string('task', 'family:reasoning', "task, comma list, family or 'all'")
_EPISODES = flags.DEFINE_integer('episodes', 100, 'oracle episodes per task (one batch)')
_SEED = flags.DEFINE_integer('seed', 7, 'seed stream of --split')
_SPLIT = flags.DEFINE_enum('split', 'eval', ['eval', 'train'], 'which split the oracle episodes come from')
_CKPT = flags.DEFINE_string('ckpt_dir', None, 'release or checkpoint dir of a planner with a step selector')
_JSON = flags.DEFINE_string('json', None, 'write the rows here')


def main(argv):
  del argv
  c = cli.diagnostic_config(_CONFIG.value, _TASK.value, _EPISODES.value, _CKPT.value)
  c.method = 'select_subprompt'
  from experiments.configs import eval as eval_configs
  import jax
  import numpy as np
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.nn import selector
  models, params, prov = cli.load_trained(c, ('planner',))
  pp = params['planner']
  score = jax.jit(lambda p, x0, xi, pr, t, r, m: selector.selector_loss(
      models.select_logits(p, x0, xi, pr), t, r, m)[1])
  rows = []
  for task in c.tasks:
    chain = cli.oracle_chains(c, eval_configs.make_eval_env(c, task, c.level), task, _SPLIT.value, _SEED.value)
    prompt = models_lib.Prompt.from_batch(chain)
    frames, valid = chain['frames'], np.asarray(chain['action_valid']).astype(bool)
    sums, n = {}, 0
    for k in range(valid.shape[1]):
      idx = np.flatnonzero(valid[:, k])
      if not idx.size:
        continue
      pick = lambda x: np.asarray(x)[idx]
      sub = jax.tree.map(pick, models_lib.Prompt(prompt.tokens, prompt.img_ref, prompt.mask,
                                                 prompt.bank_images, prompt.bank_mask))
      m = score(pp, pick(frames[:, 0]), pick(frames[:, k]), sub, pick(chain['sub_tokens'][:, k]),
                pick(chain['sub_img_ref'][:, k]), pick(chain['sub_mask'][:, k]))
      for key, v in m.items():
        sums[key] = sums.get(key, 0.0) + float(v) * idx.size
      n += idx.size
    row = dict(task=task, steps=n, **{k: v / max(n, 1) for k, v in sums.items()})
    rows.append(row)
    print(f"[selector_accuracy] {task}: whole sub-prompts {row['exact']:.3f}, words {row['word_acc']:.3f}, "
          f"bank slots {row['ref_acc']:.3f}, steps {n}", flush=True)
  if _JSON.value:
    cli.write_json(_JSON.value, {**cli.provenance(), 'split': _SPLIT.value, 'seed': _SEED.value,
                                 'episodes_per_task': c.episodes, 'planner': prov['planner'], 'rows': rows})
    print(f'wrote {_JSON.value}')


if __name__ == '__main__':
  cli.run(main)
