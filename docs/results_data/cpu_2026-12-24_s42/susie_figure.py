"""Session 42's figure (docs/img/training/s42_susie_chains.png): the first subgoal each planner imagines
from x_0 (eval.chains' autoregressive mode, the closed loop's sampler and seeds) for eval episodes 0-5
of rearrange L1 eval seed 0, as in session 41's figure. Rows: x_0, the true x_1, the control
(releases/cpu_tiny_scene, CoTDiffusion) and its SuSIE-style twin (no alignment tokens); columns:
episodes; each cell the top view above the front view, 3x.

  python docs/results_data/cpu_2026-12-24_s42/susie_figure.py

(one-off: it reads the git-ignored runs/abl_susie_release that docs/training.md, session 42 rebuilds)
"""
import numpy as np

from cotdiff_jax import eval as evallib
from cotdiff_jax.eval import chains as chainlib
from envs.tabletop import render
from experiments import cli
from experiments.configs import eval as eval_configs

PLANNERS = (('control', 'releases/cpu_tiny_scene', 'cotdiff'), ('SuSIE-style', 'runs/abl_susie_release', 'susie'))
SHOW, BATCH, SCALE = 6, 19, 3   # 19 episodes: the batch of session 41's figure, so the same samples


def cells(frames):
  """[E, V, H, W, 3] -> one row image, views stacked, 1-pixel white borders."""
  e, v, h, w, _ = frames.shape
  x = np.pad(frames.reshape(e, v * h, w, 3), ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=255)
  return x.transpose(1, 0, 2, 3).reshape(v * h + 2, e * (w + 2), 3)


def main():
  chain, rows = None, []
  for name, ckpt, method in PLANNERS:
    c = cli.diagnostic_config(eval_configs.get_config('tiny'), 'rearrange', BATCH, ckpt)
    c.method = method   # susie: the dir's SuSIE-trained stage (eval._ckpt_dir)
    models, params, prov = cli.load_trained(c, ('planner',))
    if chain is None:
      chain = cli.oracle_chains(c, eval_configs.make_eval_env(c, 'rearrange', c.level), 'rearrange', 'eval', 0)
      frames = np.asarray(chain['frames'])
      rows = [cells(frames[:SHOW, 0]), cells(frames[:SHOW, 1])]
    generate = chainlib.make_generator(models, evallib.settings_from_config(c), use_align=method == 'cotdiff')
    gen = generate(params['planner'], chain, chainlib.sampler_keys(0, 0, BATCH), 'autoregressive')
    rows.append(cells(np.asarray(gen)[:SHOW, 0]))
    print(f"{name}: {prov['planner']['source']}")
  img = np.concatenate(rows, 0).repeat(SCALE, 0).repeat(SCALE, 1)
  out = 'docs/img/training/s42_susie_chains.png'
  render.write_png(out, img)
  print(f'wrote {out}: rows x_0, true x_1, ' + ', '.join(n for n, _, _ in PLANNERS))


if __name__ == '__main__':
  main()
