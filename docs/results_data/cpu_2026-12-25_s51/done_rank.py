"""Session 51 probe: at step 1 of same_texture / same_shape oracle episodes, does the done head score the
object moved at step 0 above the other one still to do? (the pointer can only use it if so)

  python docs/results_data/cpu_2026-12-25_s51/done_rank.py --ckpt_dir runs/rsn_select7_release \
      --task same_texture,same_shape --episodes 50 --seed 7 [--config=experiments/configs/eval.py:gpu]

A one-off of session 51 (the numbers are in docs/results_cpu_tiny.md), kept beside them as their source."""
from experiments import cli
_CONFIG = cli.define_config('eval')
_FLAGS = cli.OracleDiagnosticFlags('same_texture,same_shape', 'release dir', 50)

def main(argv):
  c = _FLAGS.config(_CONFIG.value)
  c.method = 'select_subprompt'
  import jax, numpy as np
  from cotdiff_jax import models as models_lib
  from cotdiff_jax.nn import selector
  models, params, prov = cli.load_trained(c, ('planner',))
  pp = params['planner']
  f = jax.jit(lambda p, x0, xi, pr: models.select_logits(p, x0, xi, pr)['done'])
  for task in c.tasks:
    ch = _FLAGS.oracle_chain(c, task)
    valid = np.asarray(ch['action_valid']).astype(bool)
    idx = np.flatnonzero(valid[:, 1])
    pick = lambda x: np.asarray(x)[idx]
    pr = jax.tree.map(pick, models_lib.Prompt.from_batch(ch))
    done = np.asarray(f(pp, pick(ch['frames'][:, 0]), pick(ch['frames'][:, 1]), pr))
    slot = lambda k: np.asarray(selector.first_image_slot(pick(ch['sub_tokens'][:, k]), pick(ch['sub_img_ref'][:, k]), pick(ch['sub_mask'][:, k])))
    s0, s1 = slot(0), slot(1)
    r = np.arange(idx.size)
    ok = (s0 > 0) & (s1 > 0) & (s0 != s1)
    hi = done[r, s0] > done[r, s1]
    print(f'{task}: step 1, done head ranks the moved object above the one to do in {hi[ok].mean():.3f} of {ok.sum()} '
          f'(mean logit moved {done[r, s0][ok].mean():+.2f}, to do {done[r, s1][ok].mean():+.2f})', flush=True)

if __name__ == '__main__':
  cli.run(main)
