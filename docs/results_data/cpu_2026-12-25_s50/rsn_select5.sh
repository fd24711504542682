# Session 50: rsn_select3.sh (the set-valued target), on same_texture and same_shape
# datasets whose oracle ties are shuffled per episode (gen_shuffled.sh): on the benchmark's own episodes
# "always the higher slot" is right on every training step of the set target, which v3 and v4 learned.
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select5 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train_shuffled','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train_shuffled','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order \
  --config.per_device_batch=32 --resume --export runs/rsn_select5_release --noprogress
