"""python -m experiments.pretrain_align [--config=experiments/configs/train.py:tiny|gpu] [--config.x=y] [--resume]

Stage 1: S and D on mask prediction (BCE + dice), mask IoU reported.
Checkpoints: <workdir>/align/ckpt, logs: <workdir>/align/logs (docs/training.md).
"""
from absl import app, flags

from experiments import cli

_CONFIG = cli.define_config('train')
_RESUME = flags.DEFINE_bool('resume', False, 'continue from the latest checkpoint of this stage')


def main(argv):
  del argv
  from cotdiff_jax.train import sharding
  sharding.maybe_initialize_distributed()        # before any other JAX call
  from cotdiff_jax.train import loop
  c = _CONFIG.value
  loop.run_stage(c, 'align', resume=_RESUME.value, command=cli.command_line(),
                 make_hooks=None)


if __name__ == '__main__':
  app.run(main)
