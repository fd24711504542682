# Session 46: the SuSIE-with-sub-prompts twin of releases/cpu_tiny_scene on rearrange (2-core CPU): session 42's
# susie_arm.sh with --stages susie_subprompt (E conditioned on the step's privileged sub-prompt, no S); the data
# regenerated with session 20's command (510 oracle successes, as then). F: releases/cpu_tiny_scene/policy.
set -e
T0=$(date +%s)
[ -d data/rearrange_tiny_train ] || python -m experiments.generate_data --task rearrange --episodes 512 --seed 0 --config.env.height=32 --config.env.width=64 --config.batch_size=32 --out data/rearrange_tiny_train > logs_s46/rea_data.log 2>&1
echo "data at $(( $(date +%s) - T0 )) s"
COMMON="--config.data.source=dataset --config.data.dirs=('data/rearrange_tiny_train',) --stage_steps susie_subprompt=1600 --config.model.prompt.image_grid=(2,4) --config.model.unet.spatial_align=True --config.model.unet.scene_concat=True --config.diffusion.grid_every=800 --resume --noprogress"
python -m experiments.train_all --config.workdir=runs/rea_subprompt $COMMON --stages susie_subprompt --export runs/rea_subprompt_release > logs_s46/rea_subprompt.log 2>&1
echo "trained at $(( $(date +%s) - T0 )) s"
cp -r releases/cpu_tiny_scene/policy runs/rea_subprompt_release/
python -m experiments.evaluate --ckpt_dir runs/rea_subprompt_release --task rearrange --episodes 100 --seeds 0,1,2 --batch 100 --method susie_subprompt --json logs_s46/rea_subprompt_eval.json --resume --no_progress > logs_s46/rea_subprompt_eval.log 2>&1
echo "evaluated at $(( $(date +%s) - T0 )) s"
