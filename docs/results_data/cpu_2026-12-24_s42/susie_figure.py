"""Session 42's figure (docs/img/training/s42_susie_chains.png): the first subgoal each planner imagines
from x_0 (eval.chains' autoregressive mode, the closed loop's sampler and seeds) for eval episodes 0-5
of rearrange L1 eval seed 0, as in session 41's figure. Rows: x_0, the true x_1, the control
(releases/cpu_tiny_scene, CoTDiffusion) and its SuSIE-style twin (no alignment tokens); columns:
episodes; each cell the top view above the front view, 3x.

  python docs/results_data/cpu_2026-12-24_s42/susie_figure.py

(one-off: it reads the git-ignored runs/abl_susie_release that docs/training.md, session 42 rebuilds)
"""
import importlib.util
import os

# Session 41's figure script draws the rows; this one only names the planners.
_S41 = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'cpu_2026-12-24_s41', 'ablation_figure.py')
_spec = importlib.util.spec_from_file_location('s41_ablation_figure', _S41)
s41 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(s41)

PLANNERS = (('control', 'releases/cpu_tiny_scene', 'cotdiff'), ('SuSIE-style', 'runs/abl_susie_release', 'susie'))

if __name__ == '__main__':
  s41.draw(PLANNERS, 'docs/img/training/s42_susie_chains.png')
