# Session 48: the step selector on session 45's tiny reasoning sub-prompt planner (CPU): a head on its S
# (session 22's, frozen), trained to predict the step's sub-prompt; E and F unchanged.
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select2 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.per_device_batch=32 --resume --export runs/rsn_select2_release --noprogress
