# Session 49 (written in session 48, run in 49): the step selector of rsn_select2.sh (session 48) with
# select.train_align=True: S's alignment module fine-tuned with the head; E and F unchanged. 2000 steps.
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select_al --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-2000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.per_device_batch=32 --config.select.train_align=True --resume --export runs/rsn_select_al_release --noprogress
