"""Does the step selector name the oracle's next step? Its sub-prompt (from S(x_0, x_k, P) at every
keyframe k of oracle episodes) against the one the oracle's plan gives there: one row per task with the
share of whole sub-prompts right (what E is shown), of words right and of bank slots right at image
tokens, over the steps the oracle made, each also by env step; and exact_any_order, whole sub-prompts
right when the object to move may be any the oracle's episode moves from that step on (its tie-break
between equally valid objects not counted; an upper bound where the order matters). With a done head
(model config selector.done_head) also done_acc and done_recall: which bank objects it calls already
moved against the oracle episode's moved masks. A selector with memory (selector.memory) is given the
oracle's earlier sub-prompts as its own. Closed-loop frames drift from oracle keyframes; this is
the selector's accuracy where its inputs are the benchmark's own.

  python -m experiments.diagnostics.selector_accuracy --ckpt_dir runs/rsn_select_release \
      --task family:reasoning --episodes 100 --seed 7 [--split train] [--json FILE]

--ckpt_dir is a planner checkpoint or release with a step selector (train_all --stages select).
"""
from __future__ import annotations

from experiments import cli

_CONFIG = cli.define_config('eval')
_FLAGS = cli.OracleDiagnosticFlags('family:reasoning', 'release or checkpoint dir of a planner with a step selector', 100)


def main(argv):
  del argv
  c = _FLAGS.config(_CONFIG.value)
  c.method = 'select_subprompt'
  import jax
  import numpy as np
  from cotdiff_jax import data
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.nn import selector
  from envs.tabletop.tasks import registry
  models, params, prov = cli.load_trained(c, ('planner',))
  pp = params['planner']
  @jax.jit
  def score(p, x0, xi, pr, t, r, m, allowed, allowed_any, done, memory):
    logits = models.select_logits(p, x0, xi, pr, memory=memory)   # one selector pass for every score
    loose = selector.right_up_to_order(selector.decode_subprompt(logits), (t, r, m), allowed_any)
    out = {**selector.selector_loss(logits, t, r, m, allowed=allowed)[1], 'exact_any_order': loose.mean()}
    if 'done' in logits:
      out.update(selector.done_loss(logits['done'], done, pr.bank_mask)[1])
    return out
  rows = []
  for task in c.tasks:
    chain = _FLAGS.oracle_chain(c, task)
    prompt = models_lib.Prompt.from_batch(chain)
    frames, valid = chain['frames'], np.asarray(chain['action_valid']).astype(bool)
    sums, counts, n, by_step, n_by_step, loose_by_step, set_by_step = {}, {}, 0, [], [], [], []
    done_by_step = []
    subs = tuple(np.asarray(chain[f]) for f in ('sub_tokens', 'sub_img_ref', 'sub_mask'))
    kb = np.asarray(chain['bank_mask']).shape[-1]
    free = np.full(valid.shape[:1], registry.get_task(task, c.level).order_free)
    allowed_at = lambda k, f: np.asarray(selector.allowed_first_objects(
        *subs, valid, np.full(valid.shape[:1], k, np.int32), f, kb))
    for k in range(valid.shape[1]):
      idx = np.flatnonzero(valid[:, k])
      if not idx.size:
        continue
      pick = lambda x: np.asarray(x)[idx]
      tokens, img_ref, mask = (pick(chain[f][:, k]) for f in ('sub_tokens', 'sub_img_ref', 'sub_mask'))
      done = data.moved_before(pick(chain['moved']), np.full(idx.size, k, np.int32), kb)
      # A selector with memory is shown the oracle's earlier sub-prompts, as in training.
      memory = selector.memory_before(*(x[idx] for x in subs), valid[idx], np.full(idx.size, k, np.int32), kb)
      m = score(pp, pick(frames[:, 0]), pick(frames[:, k]), jax.tree.map(pick, prompt), tokens, img_ref, mask,
                allowed_at(k, free)[idx], allowed_at(k, np.ones_like(free))[idx], done, memory)
      # Each metric's mean over its own units: steps, word positions, image tokens, bank objects.
      objects = int(np.sum(np.asarray(prompt.bank_mask)[idx][:, 1:]))
      units = {'exact': idx.size, 'exact_set': idx.size, 'exact_any_order': idx.size,
               'word_acc': mask.shape[0] * mask.shape[1], 'ref_acc': int(np.sum(mask & (tokens == selector.IMG))),
               'done_acc': objects, 'done_recall': int(np.sum(np.asarray(done)))}
      if 'done_acc' in m:
        done_by_step.append(float(m['done_acc']))
      for key, v in m.items():
        sums[key] = sums.get(key, 0.0) + float(v) * units[key]
        counts[key] = counts.get(key, 0) + units[key]
      loose_by_step.append(float(m['exact_any_order']))
      set_by_step.append(float(m['exact_set']))
      n += idx.size
      by_step.append(float(m['exact']))
      n_by_step.append(int(idx.size))
    # Per env step: a step-0 choice needs only the prompt and x_0; later ones need what is done already.
    row = dict(task=task, steps=n, exact_by_step=by_step, steps_by_step=n_by_step,
               exact_set_by_step=set_by_step, exact_any_order_by_step=loose_by_step,
               **({'done_acc_by_step': done_by_step} if done_by_step else {}),
               **{k: v / max(counts[k], 1) for k, v in sums.items()})
    rows.append(row)
    print(f"[selector_accuracy] {task}: whole sub-prompts {row['exact']:.3f}, words {row['word_acc']:.3f}, "
          f"bank slots {row['ref_acc']:.3f}, steps {n}; whole by env step "
          f"{' '.join(f'{x:.2f}' for x in by_step)}; the task's order allowed {row['exact_set']:.3f} "
          f"({' '.join(f'{x:.2f}' for x in set_by_step)}); any later object allowed "
          f"{row['exact_any_order']:.3f} "
          f"({' '.join(f'{x:.2f}' for x in loose_by_step)})"
          + (f"; done head right {row['done_acc']:.3f} ({' '.join(f'{x:.2f}' for x in done_by_step)}), "
             f"done objects found {row['done_recall']:.3f}" if done_by_step else ''), flush=True)
    _FLAGS.write_rows(c, rows, prov)


if __name__ == '__main__':
  cli.run(main)
