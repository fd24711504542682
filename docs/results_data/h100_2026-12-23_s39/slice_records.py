"""Episodes [0, N) of every per-episode record in SRC, written to DST in the same format.

  python docs/results_data/h100_2026-12-23_s39/slice_records.py SRC DST N

Session 39 committed 16 of its 50 episodes per task (the records of all 50 come to 18.5 MB, more than
a device call's carry can spare); episode i is the same episode in both, so the oracle-subgoal and
CoTDiffusion records still pair by episode index."""
import glob
import os
import sys

from cotdiff_jax.eval import records


def main(src: str, dst: str, n: int) -> None:
  for js in sorted(glob.glob(os.path.join(src, '*.json'))):
    name = os.path.basename(js)[:-5]
    if not os.path.isfile(os.path.join(src, name + '.npz')):
      continue
    arrays, doc = records.load_records(src, name)
    total = len(arrays['episode_index'])
    if total < n:
      raise SystemExit(f'{name}: {total} episodes, fewer than {n}')
    meta = dict(doc['meta'], episodes=n, sliced_from_episodes=total)
    records.save_records(dst, name, {k: v[:n] for k, v in arrays.items()}, meta)
    print(f'{name}: episodes 0-{n - 1} of {total}')


if __name__ == '__main__':
  main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
