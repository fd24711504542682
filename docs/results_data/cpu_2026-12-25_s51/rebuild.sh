# Session 51: rebuild session 44's tiny reasoning datasets, session 50's shuffled ones and session 45's
# sub-prompt planner (this checkout is fresh: data/ and runs/ are git-ignored).
set -e
T0=$(date +%s)
for T in same_shape pick_in_order_then_restore same_texture manipulate_old_neighbor; do
  [ -d data/${T}_tiny_train ] || python -m experiments.generate_data --task $T --episodes 256 --seed 0 --out data/${T}_tiny_train \
    --config.env.height=32 --config.env.width=64 --config.batch_size=32
  echo "data $T $(( $(date +%s) - T0 )) s"
done
for t in same_texture same_shape; do
  [ -d data/${t}_tiny_train_shuffled ] || python -m experiments.generate_data --task $t --level L1 --split train --episodes 256 --seed 0 \
    --config.batch_size=32 --config.env.height=32 --config.env.width=64 --config.shuffled_ties=True \
    --out data/${t}_tiny_train_shuffled
  echo "shuffled $t $(( $(date +%s) - T0 )) s"
done
mkdir -p runs/s22_rsn
[ -d runs/s22_rsn/diffusion ] || { mkdir -p runs/s22_rsn/diffusion; git archive 7452e26 releases/cpu_tiny_reasoning/diffusion | tar -x -C runs/s22_rsn/diffusion --strip-components=3; }
python -m experiments.train_all --config.workdir=runs/rsn_subprompt --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train','data/manipulate_old_neighbor_tiny_train')" \
  --stages susie_subprompt --stage_steps susie_subprompt=1500 "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/s22_rsn/diffusion --config.init_from_other_variant=True \
  --resume --export runs/rsn_subprompt_release
echo "planner $(( $(date +%s) - T0 )) s"
