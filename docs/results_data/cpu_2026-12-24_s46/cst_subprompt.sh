# Session 46: the SuSIE-with-sub-prompts twin of session 27's tiny constraints continuation (2-core CPU):
# session 40's cst_susie recipe with --stages susie_subprompt. Needs runs/s23_cst/diffusion (git show
# d4f389b:releases/cpu_tiny_constraints/diffusion/{manifest.json,params.npz}). F: releases/cpu_tiny_constraints/policy.
set -e
T0=$(date +%s)
for T in sweep_without_exceeding sweep_without_touching; do
  [ -d data/${T}_tiny_train ] || python -m experiments.generate_data --task $T --episodes 256 --seed 0 --out data/${T}_tiny_train \
    --config.env.height=32 --config.env.width=64 --config.batch_size=32 > logs_s46/cst_data_$T.log 2>&1
done
echo "data at $(( $(date +%s) - T0 )) s"
python -m experiments.train_all --config.workdir=runs/cst_subprompt --config.data.source=dataset \
  "--config.data.dirs=('data/sweep_without_exceeding_tiny_train','data/sweep_without_touching_tiny_train')" \
  --stages susie_subprompt --stage_steps susie_subprompt=1500 "--config.model.prompt.image_grid=(2,4)" --config.model.unet.spatial_align=True \
  --config.init_from=runs/s23_cst/diffusion --config.init_from_other_variant=True --resume \
  --export runs/cst_subprompt_release --noprogress > logs_s46/cst_subprompt.log 2>&1
echo "trained at $(( $(date +%s) - T0 )) s"
for S in 0 1 2; do
  python -m experiments.evaluate --ckpt_dir runs/cst_subprompt_release --config.ckpt.policy=releases/cpu_tiny_constraints/policy \
    --task family:constraints --episodes 100 --seeds $S --batch 100 --method susie_subprompt \
    --json logs_s46/cst_subprompt_eval_s$S.json --resume --no_progress > logs_s46/cst_subprompt_eval_s$S.log 2>&1
  echo "seed $S evaluated at $(( $(date +%s) - T0 )) s"
done
