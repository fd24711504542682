# Session 50: the tiny same_texture / same_shape train datasets again (same seed, scenes and env config as
# data/*_tiny_train), with the oracle's tie order shuffled per episode (--config.shuffled_ties=True).
set -e
for t in same_texture same_shape; do
  python -m experiments.generate_data --task $t --level L1 --split train --episodes 256 --seed 0 \
    --config.batch_size=32 --config.env.height=32 --config.env.width=64 --config.shuffled_ties=True \
    --out data/${t}_tiny_train_shuffled
done
