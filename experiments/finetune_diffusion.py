"""python -m experiments.finetune_diffusion [--config=experiments/configs/train.py:tiny|gpu] [--config.x=y] [--resume]

Stage 2: E with Eq. 2 (forward + backward), S loaded from stage 1 (frozen or fine-tuned), EMA, PNG grids.
Checkpoints: <workdir>/diffusion/ckpt, logs: <workdir>/diffusion/logs (docs/training.md).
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
  loop.run_stage(c, 'diffusion', resume=_RESUME.value, command=cli.command_line(),
                 make_hooks=loop.grid_hooks(c))


if __name__ == '__main__':
  app.run(main)
