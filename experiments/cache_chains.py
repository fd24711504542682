"""Rolls out a training run's on-device episodes ahead of it and keeps them in its chain cache:

  python -m experiments.cache_chains --config=experiments/configs/train.py:gpu --config.chain_cache=DIR
      [--refreshes 0,1] [the run's other --config flags]

Takes the same config as experiments.train_all and makes the chains that run would make at the refreshes
named (refresh r holds episode indices [r*E, (r+1)*E) of every data.tasks task), each saved as
DIR/<task>_r<refresh>_<key>.npz. A run with the same config and chain_cache then reads them instead of
rolling them out. The key covers the env config, the episodes, the oracle's tie rule, the envs code and
the backend, so a changed run never reads another's episodes. What it is for: a lent machine whose first
call goes to rollouts and compiles (docs/training.md, session 53): one process makes a later refresh, or
the next stage's episodes, while another trains.
"""
from __future__ import annotations

import time

from absl import flags

from experiments import cli

_CONFIG = cli.define_config('train')
_REFRESHES = flags.DEFINE_list('refreshes', ['0'], 'refresh indices to make (comma list of integers >= 0)')


def parse_refreshes(values) -> list[int]:
  try:
    out = [int(v) for v in values]
  except ValueError:
    out = [-1]
  if not out or min(out) < 0:
    raise ValueError(f'--refreshes: {",".join(values)!r} is invalid; allowed: a comma list of integers >= 0')
  return out


def main(argv):
  del argv
  from cotdiff_jax.train import source as source_lib
  from experiments.configs import train as train_cfg
  c = _CONFIG.value
  refreshes = parse_refreshes(_REFRESHES.value)
  train_cfg.validate(c)
  if not c.chain_cache:
    raise ValueError("--config.chain_cache is '': name the folder the chains go to")
  if source_lib.source_kind(c) != 'ondevice':
    raise ValueError(f'data.source resolves to {source_lib.source_kind(c)!r}; only on-device episodes are cached')
  src = source_lib.make_source(c, c.per_device_batch)
  for r in refreshes:
    t0 = time.time()
    src.task_chains(r)
    loaded = src.loaded.get(r, [])
    made = [t for t in src.tasks if t not in loaded]
    print(f'[cache_chains] refresh {r}: made {made or "none"}, already there {loaded or "none"} '
          f'({time.time() - t0:.0f} s) -> {c.chain_cache}', flush=True)


if __name__ == '__main__':
  cli.run(main)
