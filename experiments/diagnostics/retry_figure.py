"""Picture of retries after a stall, from evaluation records (docs/evaluation.md, `retried`).

  python -m experiments.diagnostics.retry_figure RECORDS.npz OUT.png [EPISODE ...]

One row per episode (default: the first three that took a retry and succeeded), top view, 4x:
x_t with the stalled primitive (red), the subgoal F was given, x_{t+1} (unchanged) with the retried
primitive (green), and x_{t+2}, what the retry did. Arrows run from the pick (push start, dot) to the
place (push end, ring). Results: docs/training.md, session 15.
"""
from __future__ import annotations

import sys
import types

import numpy as np

from envs.tabletop import render

SCALE = 4
RED, GREEN = (230, 40, 40), (40, 200, 60)


def top_pixel(xy, h: int, w: int):
  """World (x, y) -> cv2's (col, row) in the SCALE-times enlarged top view."""
  r, c = np.asarray(render.xy_to_top_pixel(xy, types.SimpleNamespace(height=h, width=w)))
  return int(round((c + 0.5) * SCALE - 0.5)), int(round((r + 0.5) * SCALE - 0.5))


def panel(img, action=None, color=None):
  import cv2
  h, w = img.shape[:2]
  out = np.ascontiguousarray(np.repeat(np.repeat(img, SCALE, 0), SCALE, 1))
  if action is not None:
    pick, place = top_pixel(action[0:2], h, w), top_pixel(action[3:5], h, w)
    for c, t in (((0, 0, 0), 5), (color, 2)):          # outlined, to stand out on any texture
      cv2.arrowedLine(out, pick, place, c, t, tipLength=0.25)
      cv2.circle(out, place, 12, c, t)
    cv2.circle(out, pick, 7, (0, 0, 0), -1)
    cv2.circle(out, pick, 5, color, -1)
  return out


def rows_of(rec, episodes):
  rows = []
  for i in episodes:
    t = int(np.flatnonzero(rec['retried'][i])[0])   # the first retried step; t - 1 stalled
    obs, sub, act = rec['observations'][i, :, 0], rec['subgoals'][i, :, 0], rec['actions'][i]
    gap = np.full((obs.shape[1] * SCALE, 6, 3), 255, np.uint8)
    cells = [panel(obs[t - 1], act[t - 1], RED), panel(sub[t - 1]), panel(obs[t], act[t], GREEN),
             panel(obs[t + 1])]
    rows.append(np.concatenate(sum([[c, gap] for c in cells], [])[:-1], 1))
  sep = np.full((6, rows[0].shape[1], 3), 255, np.uint8)
  return np.concatenate(sum([[r, sep] for r in rows], [])[:-1], 0)


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else argv
  if len(argv) < 2:
    print(__doc__, file=sys.stderr)
    return 2
  rec = np.load(argv[0])
  if 'retried' not in rec:
    raise SystemExit(f'{argv[0]} has no "retried" field: evaluate with --config.decode_retry > 0')
  episodes = [int(e) for e in argv[2:]] or list(
      np.flatnonzero(rec['retried'].any(1) & rec['success'])[:3])
  if not episodes:
    raise SystemExit('no episode took a retry and succeeded; name episodes explicitly')
  import cv2
  cv2.imwrite(argv[1], cv2.cvtColor(rows_of(rec, episodes), cv2.COLOR_RGB2BGR))
  print(f'wrote {argv[1]}: episodes {episodes}')
  return 0


if __name__ == '__main__':
  sys.exit(main())
