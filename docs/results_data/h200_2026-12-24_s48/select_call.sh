# Session 48: one device call. The step selector (stage 'select') grown onto session 47's gpu-preset
# sub-prompt planner (runs/gpu_subprompt_release/susie_subprompt, carried), trained on fresh on-device
# episodes (data seed 5), then the closed loop --method select_subprompt with the released F, the tasks
# where CoTDiffusion and privileged sub-prompts differ most first (an evaluation cut by the call keeps
# its finished (task, seed) pairs).
# usage: COTDIFF_GIT_COMMIT=<sha> [STEPS=1500 SHARE=55 XFLAGS=] bash docs/results_data/h200_2026-12-24_s48/select_call.sh SECONDS
#   SHARE: the percent of SECONDS given to training (100 = train only; the release comes back in gpu_select.tar.part*)
CALL=${1:-520}; T0=$(date +%s); source experiments/device/setup.sh
B="--config.model.abstract.spatial=True --config.model.unet.scene_concat=True \
  --config.init_from=runs/gpu_subprompt_release/susie_subprompt --config.data.seed=5 \
  --config.model.unet.start_concat=True --config.model.unet.start_concat_words=('restore',) $XFLAGS"
N=${STEPS:-1500}; PACK_CACHE=0 NAME=gpu_select STEPS=select=$N EXTRA="$B --config.data.refresh_every=$N --stages select" \
  bash experiments/device/gpu_train.sh $(( CALL * ${SHARE:-55} / 100 ))
L=$(( CALL - ($(date +%s) - T0) ))
TL=pick_in_order_then_restore,same_shape,manipulate_old_neighbor,rearrange_then_restore,same_texture,rearrange,sweep_without_touching,sweep_without_exceeding
[ $L -gt 120 ] && [ -d runs/gpu_select_release/select ] && PACK_CACHE=0 REL=runs/gpu_select_release TAG=select_ TASKS=$TL \
  EVAL_EXTRA="--config.ckpt.policy=releases/gpu_h100/policy" bash experiments/device/gpu_eval.sh $L 100 select_subprompt
echo "select_call took $(( $(date +%s) - T0 )) s"
