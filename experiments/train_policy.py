"""python -m experiments.train_policy [--config=experiments/configs/train.py:tiny|gpu] [--config.x=y] [--resume]

Policy F by imitation (x_i, x_{i+1}) -> oracle primitive; --config.policy.head=abstract trains the VIMA-style baseline (prompt, x_i) -> primitive.
Checkpoints: <workdir>/policy/ckpt, logs: <workdir>/policy/logs (docs/training.md).
"""

from experiments import cli

main = cli.stage_command('policy')

if __name__ == '__main__':
  cli.run(main)
