"""A compile cache brought back by pack_cache.sh, cut down to the entries a call needs, to fit the carry.

Everything a device call carries (tracked files, .whlgpu/, the cache) must fit in 64 MiB. A full cache of
all stages (30 MB in session 9) may not fit beside the releases; the entries of the first stages do. The
cache holds one file per compiled program, written in compile order, so the entries a stage needs are
those written before the first program of the stage after it (e.g. `jit_init_planner`, which stage 1
compiles first, ends what the policy stage and the rollouts need).

    python3 experiments/device/cache_subset.py SRC_DIR DST_DIR --before jit_init_planner
    # SRC_DIR: the jax_cache.tar.part* of a reply; DST_DIR (e.g. .jaxcache_in): parts setup.sh restores
"""
import argparse
import io
import os
import tarfile

PART = 15 * 1024 * 1024


def main():
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('src')
  ap.add_argument('dst')
  ap.add_argument('--before', required=True, help='name prefix of the first program left out')
  a = ap.parse_args()
  parts = sorted(p for p in os.listdir(a.src) if p.startswith('jax_cache.tar.part'))
  if not parts:
    raise SystemExit(f'cache_subset: no jax_cache.tar.part* in {a.src}')
  blob = b''.join(open(os.path.join(a.src, p), 'rb').read() for p in parts)
  src = tarfile.open(fileobj=io.BytesIO(blob))
  members = [m for m in src.getmembers() if m.isfile()]
  cut = [m.mtime for m in members if os.path.basename(m.name).startswith(a.before)]
  if not cut:
    raise SystemExit(f'cache_subset: no entry named {a.before}* in the cache')
  keep = [m for m in members if m.mtime < min(cut)]
  out = io.BytesIO()
  with tarfile.open(fileobj=out, mode='w') as dst:
    for m in keep:
      dst.addfile(m, src.extractfile(m))
  data = out.getvalue()
  os.makedirs(a.dst, exist_ok=True)
  for i in range(0, len(data), PART):
    with open(os.path.join(a.dst, f'jax_cache.tar.part{i // PART:02d}'), 'wb') as f:
      f.write(data[i:i + PART])
  print(f'cache_subset: {len(keep)} of {len(members)} entries, {len(data) / 2**20:.1f} MiB -> {a.dst}')


if __name__ == '__main__':
  main()
