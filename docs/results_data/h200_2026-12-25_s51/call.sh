# Session 51, one device call: does the step selector's done head learn at the gpu preset's 64 x 128
# pixels, where at the tiny 32 x 64 it found almost none of the objects already in the base
# (docs/results_cpu_tiny.md, session 51)? Grown onto the released planner's S (releases/gpu_h100/diffusion,
# init_from_other_variant: only S's tokens, the prompt and the bank reach the head, so no sub-prompt E is
# needed to measure it; session 47's sub-prompt planner was never tracked), trained on the four reasoning
# tasks' on-device episodes (data seed 5, oracle ties shuffled), the set target, the frame tokens and the
# class-balanced done term x3 (tiny v9's switches), 3000 steps; then selector_accuracy (eval split, seed 7).
# usage: COTDIFF_GIT_COMMIT=<sha> [STEPS=3000 XFLAGS=] bash docs/results_data/h200_2026-12-25_s51/call.sh SECONDS
CALL=${1:-580}; T0=$(date +%s); source experiments/device/setup.sh
left() { echo $(( CALL - ($(date +%s) - T0) )); }
SEL=runs/gpu_select_done_release; N=${STEPS:-3000}
B="--config.model.abstract.spatial=True --config.model.unet.scene_concat=True \
  --config.model.unet.start_concat=True --config.model.unet.start_concat_words=('restore',)"
if [ ! -d $SEL/select ]; then
  PACK_CACHE=0 NAME=gpu_select_done STEPS=select=$N EXPORT=$SEL EXTRA="$B --stages select \
    --config.init_from=releases/gpu_h100/diffusion --config.init_from_other_variant=True --config.data.seed=5 \
    --config.data.tasks=('same_shape','pick_in_order_then_restore','same_texture','manipulate_old_neighbor') \
    --config.data.refresh_every=$N --config.data.shuffled_ties=True --config.select.target=any_order \
    --config.model.selector.frame_tokens=True --config.model.selector.done_head=True \
    --config.select.done_balance=True --config.select.done_weight=3 $XFLAGS" \
    bash experiments/device/gpu_train.sh $(( $(left) - 130 )) > $OUT/select.txt 2>&1
  rm -f $OUT/gpu_select_done.tar.part*   # the weights stay on the machine; the metrics come back below
  cp runs/gpu_select_done/select/logs/metrics.jsonl $OUT/select_metrics.jsonl 2>/dev/null
  cp $SEL/select/manifest.json $OUT/select_manifest.json 2>/dev/null
  tail -n 4 $OUT/select.txt
fi
if [ -d $SEL/select ] && [ $(left) -gt 60 ]; then
  timeout $(( $(left) - 15 )) python3 -m experiments.diagnostics.selector_accuracy --config=experiments/configs/eval.py:gpu \
    --ckpt_dir $SEL --task ${ACC_TASKS:-same_shape,same_texture,pick_in_order_then_restore} --episodes 100 --seed 7 \
    --json $OUT/selector_accuracy.json 2>&1 | xla_quiet | grep selector_accuracy | cut -c1-700 | tee $OUT/acc.txt
fi
nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print(jax.__version__)"
echo "call took $(( $(date +%s) - T0 )) s"
