"""python -m experiments.finetune_diffusion [--config=experiments/configs/train.py:tiny|gpu] [--config.x=y] [--resume]

Stage 2: E with Eq. 2 (forward + backward), S loaded from stage 1 (frozen or fine-tuned), EMA, PNG grids.
Checkpoints: <workdir>/diffusion/ckpt, logs: <workdir>/diffusion/logs (docs/training.md).
"""

from experiments import cli

main = cli.stage_command('diffusion')

if __name__ == '__main__':
  cli.run(main)
