"""python -m experiments.export [--ckpt DIR] [--out DIR] [--dtype bfloat16|float32] [--which ema|params]

Writes a parameters-only release (params.npz + manifest.json, docs/training.md) from a stage's
checkpoint; default: the tiny preset's stage-2 checkpoint, EMA weights, bf16.
"""
import os

from absl import flags

from experiments import cli

_CKPT = flags.DEFINE_string('ckpt', os.path.join('runs', 'tiny', 'diffusion', 'ckpt'), 'checkpoint dir')
_OUT = flags.DEFINE_string('out', None, 'release dir (default: <ckpt>/../release)')
_DTYPE = flags.DEFINE_enum('dtype', 'bfloat16', ['bfloat16', 'float32'], 'stored dtype')
_WHICH = flags.DEFINE_enum('which', 'ema', ['ema', 'params'], 'EMA or raw weights')
_STEP = flags.DEFINE_integer('step', None, 'checkpoint step (default: latest)')


def main(argv):
  del argv
  from cotdiff_jax.train import release
  out = _OUT.value or os.path.join(os.path.dirname(os.path.abspath(_CKPT.value)), 'release')
  m = release.export(_CKPT.value, out, _DTYPE.value, _WHICH.value, _STEP.value)
  print(f'release of {m["stage"]} step {m["steps"]} ({m["num_params"]} params, {m["dtype"]}) -> {out} '
        f'sha256 {m["sha256"][:16]}')


if __name__ == '__main__':
  cli.run(main)
