# Session 50: rsn_select3.sh (the set-valued target) with the head also reading V's patch tokens of x_0 and x_i
# (model.selector.frame_tokens): where each object started and stands now, which S's tokens need not tell.
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select4 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order --config.model.selector.frame_tokens=True \
  --config.per_device_batch=32 --resume --export runs/rsn_select4_release --noprogress
