# Session 51: session 50's v5 (rsn_select5.sh: the set target on the shuffled datasets) with the done head
# (model.selector.done_head=True: which bank objects the episode has moved already, from the rollouts'
# moved masks, trained beside the sub-prompt with select.done_weight=1).
# Needs the shuffled datasets and runs/rsn_subprompt_release (docs/results_data/cpu_2026-12-25_s51/rebuild.sh).
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select7 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train_shuffled','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train_shuffled','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order --config.model.selector.done_head=True \
  --config.per_device_batch=32 --resume --export runs/rsn_select7_release --noprogress
