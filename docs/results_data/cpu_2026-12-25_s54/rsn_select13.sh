# Session 54: v11 (rsn_select11.sh) with four times the manipulate_old_neighbor episodes: 768 more from
# seed stream 1 beside the 256 of stream 0 (train split both). Why: v11 names that task's second step
# right on 1.00 of its own training episodes, 0.38 of other train-split episodes and 0.14 of eval-split
# ones (selector11_accuracy_mon_*.json): it memorises which object stood where instead of learning the
# relation.
set -e
[ -d data/manipulate_old_neighbor_tiny_train_s1 ] || python -m experiments.generate_data --task manipulate_old_neighbor \
  --episodes 768 --seed 1 --out data/manipulate_old_neighbor_tiny_train_s1 \
  --config.env.height=32 --config.env.width=64 --config.batch_size=32
python -m experiments.train_all --config.workdir=runs/rsn_select13 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train_shuffled','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train_shuffled','data/manipulate_old_neighbor_tiny_train','data/manipulate_old_neighbor_tiny_train_s1')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order --config.model.selector.memory=True --config.model.selector.copy_pointer=True \
  --config.per_device_batch=32 --resume --export runs/rsn_select13_release --noprogress
