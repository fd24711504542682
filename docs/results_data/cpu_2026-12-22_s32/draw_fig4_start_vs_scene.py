"""Fig. 4-style rows of rearrange episodes 5 and 6 (eval seed 0): the x_0-concat planner (fails both on the
CPU and on the H200), session 31's planner (solves both), the oracle's keyframes."""
import numpy as np
from experiments import report
from envs.tabletop import render
R = 'docs/results_data/cpu_2026-12-22_s32/fig4_records/{}/{}_rearrange_L1_s0.npz'
start, scene = np.load(R.format('start', 'cotdiff')), np.load(R.format('scene', 'cotdiff'))
oracle = np.load(R.format('oracle', 'oracle_subgoal'))
rows, view = [], 0
for e in (5, 6):
  for a in (start, scene):
    n = max(int(a['steps'][e]), 1)
    rows.append(np.concatenate([a['observations'][e, :1, view], a['subgoals'][e, :n, view]]))
    rows.append(a['observations'][e, :n + 1, view])
  ng = max(int(oracle['steps'][e]), 1)
  rows.append(np.concatenate([oracle['observations'][e, :1, view], oracle['subgoals'][e, :ng, view]]))
  print(e, 'steps start', int(start['steps'][e]), 'scene', int(scene['steps'][e]), 'success', bool(start['success'][e]), bool(scene['success'][e]))
render.write_png('docs/img/results_s32/fig4_rearrange_start_vs_scene_e5e6.png', report.chain_figure(rows))
