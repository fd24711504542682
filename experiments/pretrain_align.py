"""python -m experiments.pretrain_align [--config=experiments/configs/train.py:tiny|gpu] [--config.x=y] [--resume]

Stage 1: S and D on mask prediction (BCE + dice), mask IoU reported.
Checkpoints: <workdir>/align/ckpt, logs: <workdir>/align/logs (docs/training.md).
"""

from experiments import cli

main = cli.stage_command('align')

if __name__ == '__main__':
  cli.run(main)
