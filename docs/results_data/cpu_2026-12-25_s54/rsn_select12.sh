# Session 54: v11 (rsn_select11.sh: v10 + the copy pointer) with locate (model.selector.locate=True: each bank
# object found in x_0 and x_i by attention over V's patch tokens, where it stands added to its token).
# Everything else as v11.
# Needs the shuffled datasets and runs/rsn_subprompt_release (docs/results_data/cpu_2026-12-25_s51/rebuild.sh).
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select12 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train_shuffled','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train_shuffled','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order --config.model.selector.memory=True --config.model.selector.copy_pointer=True --config.model.selector.locate=True \
  --config.per_device_batch=32 --resume --export runs/rsn_select12_release --noprogress
