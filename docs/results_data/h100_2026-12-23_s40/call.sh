# Session 40: every device call runs this (call 1 on a fresh machine, 2-3 warm): two stage-2 runs side
# by side from the released planner on data seed 4, 2000 steps each, each chained to its L1 evaluation.
# gpu_cot4 goes on as CoTDiffusion; gpu_susie as the SuSIE-style variant (init_from_other_variant).
# Training resumes if a call cut it; each evaluation resumes its partial file (--resume).
# usage: COTDIFF_GIT_COMMIT=<sha> [RUNS=susie] bash docs/results_data/h100_2026-12-23_s40/call.sh SECONDS
# RUNS (default 'cot4 susie') picks the runs: with device time for two calls only, RUNS=susie trains the
# SuSIE-style row alone (about twice the steps/s of two side by side) and leaves its evaluation the GPU.
# RUNS=subprompt (session 46) trains the SuSIE + privileged sub-prompts row the same way (gpu_subprompt),
# on the gpu preset's fused kernels since 2b41b43 (the twins above ran on the reference ones).
# XFLAGS (session 47) adds train flags, e.g. --config.model.unet.attn_impl=xla if cuDNN's attention fails its test.
CALL=${1:-575}; source experiments/device/setup.sh
B="--config.model.abstract.spatial=True --config.model.unet.scene_concat=True --config.init_from=releases/gpu_h100/diffusion \
  --config.data.seed=4 --config.model.unet.start_concat=True --config.model.unet.start_concat_words=('restore',) $XFLAGS"
T0=$(date +%s); TL=rearrange_then_restore,rearrange,pick_in_order_then_restore,same_texture,same_shape,manipulate_old_neighbor,sweep_without_exceeding,sweep_without_touching
one() {  # name, stage, extra train flags, eval method
  MEMFRAC=0.4 PACK_CACHE=0 NAME=gpu_$1 STEPS=$2=2000 EXTRA="$B --stages $2 $3" bash experiments/device/gpu_train.sh $CALL
  cp -r releases/gpu_h100/policy runs/gpu_$1_release/ 2>/dev/null; L=$(( CALL - ($(date +%s) - T0) ))
  [ -d runs/gpu_$1_release/$2 ] && MEMFRAC=0.4 PACK_CACHE=0 REL=runs/gpu_$1_release TAG=$1_ TASKS=$TL \
    bash experiments/device/gpu_eval.sh $L 100 $4
}
RUNS=${RUNS:-"cot4 susie"}
[[ " $RUNS " == *" cot4 "* ]] && { one cot4 diffusion "" cotdiff > $OUT/cot4.txt 2>&1 & }
[[ " $RUNS " == *" susie "* ]] && { one susie susie "--config.init_from_other_variant=True" susie > $OUT/susie.txt 2>&1 & }
[[ " $RUNS " == *" subprompt "* ]] && { one subprompt susie_subprompt "--config.init_from_other_variant=True" susie_subprompt > $OUT/subprompt.txt 2>&1 & }
wait; nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print(jax.__version__)"
