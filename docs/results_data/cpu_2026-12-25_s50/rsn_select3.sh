# Session 50: session 48's v2 selector run (rsn_select2.sh) with the set-valued target: in same_texture and
# same_shape (order-free tasks) the object to move may be any that a later step of the episode moves with
# the same wording (select.target=any_order); S frozen, E and F unchanged.
set -e
python -m experiments.train_all --config.workdir=runs/rsn_select3 --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train','data/manipulate_old_neighbor_tiny_train')" \
  --stages select --stage_steps select=${STEPS:-3000} "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/rsn_subprompt_release/susie_subprompt \
  --config.select.target=any_order \
  --config.per_device_batch=32 --resume --export runs/rsn_select3_release --noprogress
