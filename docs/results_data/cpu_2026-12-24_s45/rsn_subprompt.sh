# Session 45: the SuSIE-with-sub-prompts twin of session 28's tiny reasoning continuation (CPU): session 44's
# rsn_susie.sh with --stages susie_subprompt (E conditioned on the step's privileged sub-prompt, no S).
# Needs session 44's data and runs/s22_rsn/diffusion (docs/results_data/cpu_2026-12-24_s44/rsn_susie.sh makes both).
set -e
python -m experiments.train_all --config.workdir=runs/rsn_subprompt --config.data.source=dataset \
  "--config.data.dirs=('data/same_shape_tiny_train','data/pick_in_order_then_restore_tiny_train','data/same_texture_tiny_train','data/manipulate_old_neighbor_tiny_train')" \
  --stages susie_subprompt --stage_steps susie_subprompt=1500 "--config.model.prompt.image_grid=(2,4)" \
  --config.model.unet.spatial_align=True --config.init_from=runs/s22_rsn/diffusion --config.init_from_other_variant=True \
  --resume --export runs/rsn_subprompt_release --noprogress
cp -r releases/cpu_tiny_reasoning/policy runs/rsn_subprompt_release/
echo TRAINED
python -m experiments.evaluate --ckpt_dir runs/rsn_subprompt_release --config.ckpt.policy=releases/cpu_tiny_reasoning/policy \
    --task family:reasoning --episodes 100 --seeds ${SEEDS:-0,1,2} --batch 100 --method susie_subprompt \
    --json logs_s45/rsn_subprompt_eval.json --resume --no_progress
