# Session 51: rsn_select8.sh (v6 with the done head) with its term class-balanced and weighed 3x
# (select.done_balance=True: the done slots' mean and the others' weigh the same; select.done_weight=3).
# Needs the shuffled datasets and runs/rsn_subprompt_release (docs/results_data/cpu_2026-12-25_s51/rebuild.sh).
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select9 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train_shuffled','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train_shuffled','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order --config.model.selector.frame_tokens=True --config.model.selector.done_head=True --config.select.done_balance=True --config.select.done_weight=3 \
  --config.per_device_batch=32 --resume --export runs/rsn_select9_release --noprogress
