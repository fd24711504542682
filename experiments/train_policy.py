"""python -m experiments.train_policy [--config=experiments/configs/train.py:tiny|gpu] [--config.x=y] [--resume]

Policy F by imitation (x_i, x_{i+1}) -> oracle primitive; --config.policy.head=abstract trains the VIMA-style baseline (prompt, x_i) -> primitive.
Checkpoints: <workdir>/policy/ckpt, logs: <workdir>/policy/logs (docs/training.md).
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
  loop.run_stage(c, 'policy', resume=_RESUME.value, command=cli.command_line(),
                 make_hooks=None)


if __name__ == '__main__':
  app.run(main)
