# Session 41: Table 3's three ablations at tiny scale, each the control arm runs/ab_c (= releases/cpu_tiny_scene,
# docs/training.md session 20) with one change; same data, stage 1 (runs/ab_s1), steps, seeds. Run from the
# repository root after the two commands of docs/training.md, session 41; logs go to logs_s41/.
mkdir -p logs_s41
COMMON="--config.data.source=dataset --config.data.dirs=('data/rearrange_tiny_train',) --stages diffusion --stage_steps diffusion=1600 --config.model.prompt.image_grid=(2,4) --config.model.unet.spatial_align=True --config.model.unet.scene_concat=True --config.diffusion.grid_every=800 --resume --noprogress"
S1="--config.diffusion.stage1_ckpt=runs/ab_s1/align/ckpt"
arm() { name=$1; shift; python -m experiments.train_all --config.workdir=runs/abl_$name $COMMON "$@" --export runs/abl_${name}_release > logs_s41/abl_$name.log 2>&1; }
arm nobi $S1 --config.diffusion.backward=False &
arm nofc $S1 --config.diffusion.frame_concat=False --config.diffusion.residual=False &
arm nocoarse --config.diffusion.stage1_ckpt= --config.diffusion.freeze_align=False &
wait
