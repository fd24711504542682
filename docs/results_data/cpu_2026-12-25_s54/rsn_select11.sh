# Session 54: session 52's v10 (docs/results_data/cpu_2026-12-25_s52/rsn_select10.sh) with the copy
# pointer (model.selector.copy_pointer=True: the object a sub-prompt names may be copied from the prompt's
# own image tokens, whose bank slots the prompt states). Everything else as v10.
# Needs the shuffled datasets and runs/rsn_subprompt_release (docs/results_data/cpu_2026-12-25_s51/rebuild.sh).
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select11 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train_shuffled','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train_shuffled','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order --config.model.selector.memory=True --config.model.selector.copy_pointer=True \
  --config.per_device_batch=32 --resume --export runs/rsn_select11_release --noprogress
