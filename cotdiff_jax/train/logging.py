"""Training logs: JSONL (one object per logged step), TensorBoard event files (tensorboardX, no
TensorFlow needed) and a tqdm bar showing loss and steps/s; close() prints one summary line that
names the stage's checkpoint.

On resume, pass start_step: JSONL lines and TensorBoard events past it (from the interrupted run)
are dropped, so the logs read as one uninterrupted run.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Mapping

import jax
import numpy as np
import tqdm


def _scalars(metrics: Mapping) -> dict[str, float]:
  host = jax.device_get(dict(metrics))
  out = {}
  for k, v in host.items():
    a = np.asarray(v)
    if a.size == 0 or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
      continue
    out[k] = float(a.mean()) if a.size > 1 else float(a.reshape(()))
  return out


class MetricsWriter:
  def __init__(self, logdir: str, total_steps: int | None = None, start_step: int = 0,
               desc: str = 'train', tensorboard: bool = True, progress: bool = True):
    os.makedirs(logdir, exist_ok=True)
    self.logdir, self.desc = logdir, desc
    self.jsonl_path = os.path.join(logdir, 'metrics.jsonl')
    self._truncate_jsonl(start_step)
    self._jsonl = open(self.jsonl_path, 'a', buffering=1)
    self._tb = None
    if tensorboard:
      from tensorboardX import SummaryWriter
      self._tb = SummaryWriter(logdir, purge_step=start_step if start_step > 0 else None)
    self._bar = tqdm.tqdm(total=total_steps, initial=start_step, desc=desc, dynamic_ncols=True,
                          disable=not progress, file=sys.stderr)
    self._last_step, self._last_time = start_step, time.perf_counter()
    self.last: dict[str, float] = {}

  def _truncate_jsonl(self, start_step: int) -> None:
    if not os.path.exists(self.jsonl_path):
      return
    with open(self.jsonl_path) as f:
      keep = [line for line in f if line.strip() and json.loads(line).get('step', 0) <= start_step]
    with open(self.jsonl_path, 'w') as f:
      f.writelines(keep)

  def write(self, step: int, metrics: Mapping) -> dict[str, float]:
    """Logs the metrics of `step` (device arrays fine: this syncs). Returns them as floats."""
    step = int(step)
    scalars = _scalars(metrics)
    now = time.perf_counter()
    if step > self._last_step and now > self._last_time:
      scalars['steps_per_s'] = (step - self._last_step) / (now - self._last_time)
    self._last_step, self._last_time = step, now
    record = {'step': step, 'time': time.time(),
              **{k: (v if math.isfinite(v) else str(v)) for k, v in scalars.items()}}
    self._jsonl.write(json.dumps(record) + '\n')
    if self._tb is not None:
      for k, v in scalars.items():
        self._tb.add_scalar(f'{self.desc}/{k}', v, step)
    self._bar.update(step - self._bar.n)
    post = {k: f'{scalars[k]:.4g}' for k in ('loss', 'steps_per_s') if k in scalars}
    self._bar.set_postfix(post, refresh=False)
    self.last = scalars
    return scalars

  def close(self, checkpoint: str | None = None, step: int | None = None) -> str:
    """Closes files and prints (and returns) the stage's summary line."""
    self._bar.close()
    if self._tb is not None:
      self._tb.close()
    self._jsonl.close()
    step = self._last_step if step is None else step
    loss = self.last.get('loss')
    line = (f'[{self.desc}] done: {step} steps'
            + (f', final loss {loss:.4g}' if loss is not None else '')
            + f', checkpoint: {checkpoint if checkpoint else "none"}'
            + f', logs: {self.logdir}')
    print(line, flush=True)
    return line

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    if not self._jsonl.closed:
      self.close()
