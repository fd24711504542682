"""Session 41's figure (docs/img/training/s41_ablation_chains.png): the first subgoal each planner
imagines from x_0 (eval.chains' autoregressive mode, the closed loop's sampler and seeds) for eval
episodes 0-5 of rearrange L1 eval seed 0. Rows: x_0, the true x_1, then the control and the three
ablations; columns: episodes; each cell the top view above the front view, 3x.

  python docs/results_data/cpu_2026-12-24_s41/ablation_figure.py

(one-off: it reads the git-ignored runs/abl_*_release dirs that docs/training.md, session 41 rebuilds)
"""
import numpy as np

from cotdiff_jax import eval as evallib
from cotdiff_jax.eval import chains as chainlib
from envs.tabletop import render
from experiments import cli
from experiments.configs import eval as eval_configs

PLANNERS = (('control', 'releases/cpu_tiny_scene'), ('no bi-directional', 'runs/abl_nobi_release'),
            ('no coarse pretraining', 'runs/abl_nocoarse_release'), ('no frame concat', 'runs/abl_nofc_release'))
SHOW, BATCH, SCALE = 6, 19, 3   # 19 episodes: the batch size class of the evaluations (>= 19, session 39)


def cells(frames):
  """[E, V, H, W, 3] -> one row image, views stacked, 1-pixel white borders."""
  e, v, h, w, _ = frames.shape
  x = np.pad(frames.reshape(e, v * h, w, 3), ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=255)
  return x.transpose(1, 0, 2, 3).reshape(v * h + 2, e * (w + 2), 3)


def draw(planners, out):
  """One row per planner (name, ckpt[, method]; method susie = the dir's SuSIE-trained stage, no
  alignment tokens) below x_0 and the true x_1, written to out."""
  chain, rows = None, []
  for name, ckpt, *method in planners:
    method = method[0] if method else 'cotdiff'
    c = cli.diagnostic_config(eval_configs.get_config('tiny'), 'rearrange', BATCH, ckpt)
    c.method = method
    models, params, prov = cli.load_trained(c, ('planner',))
    if chain is None:   # the planners share one env config (the same data), so one set of rollouts
      chain = cli.oracle_chains(c, eval_configs.make_eval_env(c, 'rearrange', c.level), 'rearrange', 'eval', 0)
      frames = np.asarray(chain['frames'])
      rows = [cells(frames[:SHOW, 0]), cells(frames[:SHOW, 1])]
    generate = chainlib.make_generator(models, evallib.settings_from_config(c), use_align=method == 'cotdiff')
    gen = generate(params['planner'], chain, chainlib.sampler_keys(0, 0, BATCH), 'autoregressive')
    rows.append(cells(np.asarray(gen)[:SHOW, 0]))
    print(f"{name}: {prov['planner']['source']}")
  img = np.concatenate(rows, 0).repeat(SCALE, 0).repeat(SCALE, 1)
  render.write_png(out, img)
  print(f'wrote {out}: rows x_0, true x_1, ' + ', '.join(p[0] for p in planners))


if __name__ == '__main__':
  draw(PLANNERS, 'docs/img/training/s41_ablation_chains.png')
