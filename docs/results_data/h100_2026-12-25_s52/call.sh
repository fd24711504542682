# Session 52: every device call runs this; each phase is skipped once done and resumes where a call cut
# it (a warm machine keeps runs/, .state/ and the compile cache).
#  1. the gpu-preset sub-prompt planner trained again (session 47's recipe, docs/results_data/h100_2026-12-23_s40/
#     call.sh RUNS=subprompt: the released planner's E, 2000 steps as susie_subprompt on data seed 4);
#     its weights were never tracked.
#  2. the step selector with memory (model.selector.memory: the bank slots its earlier sub-prompts named)
#     grown onto it: session 51's gpu recipe (four reasoning tasks, data seed 5, oracle ties shuffled, the
#     set target, 3000 steps at batch 64) with memory in place of the frame tokens and the done head.
#  3. the closed loop --method select_subprompt on the reasoning family, F = releases/gpu_h100/policy.
#  4. selector_accuracy (eval split, seed 7) with what time is left.
# usage: COTDIFF_GIT_COMMIT=<sha> [STEPS=3000 SEL_TASKS="('rearrange',...)" EVAL_TASKS=all] bash docs/results_data/h100_2026-12-25_s52/call.sh SECONDS
#   SEL_TASKS: the selector's training tasks (default the four reasoning ones, as ran in session 52);
#   EVAL_TASKS: evaluate's --task for phases 3-4 (default those four).
CALL=${1:-580}; T0=$(date +%s); source experiments/device/setup.sh
left() { echo $(( CALL - ($(date +%s) - T0) )); }
SUB=runs/gpu_subprompt_release; SEL=runs/gpu_select_mem_release; N=${STEPS:-3000}
B="--config.model.abstract.spatial=True --config.model.unet.scene_concat=True \
  --config.model.unet.start_concat=True --config.model.unet.start_concat_words=('restore',)"
RSN=${EVAL_TASKS:-same_shape,pick_in_order_then_restore,same_texture,manipulate_old_neighbor}
if [ ! -d $SUB/susie_subprompt ]; then
  PACK_CACHE=0 NAME=gpu_subprompt STEPS=susie_subprompt=2000 EXTRA="$B --stages susie_subprompt \
    --config.init_from=releases/gpu_h100/diffusion --config.data.seed=4 --config.init_from_other_variant=True" \
    bash experiments/device/gpu_train.sh $(( $(left) - 10 )) > $OUT/subprompt.txt 2>&1
  rm -f $OUT/gpu_subprompt.tar.part*
  cp runs/gpu_subprompt/susie_subprompt/logs/metrics.jsonl $OUT/subprompt_metrics.jsonl 2>/dev/null
  cp $SUB/susie_subprompt/manifest.json $OUT/subprompt_manifest.json 2>/dev/null
  tail -n 4 $OUT/subprompt.txt
fi
if [ -d $SUB/susie_subprompt ] && [ ! -d $SEL/select ] && [ $(left) -gt 200 ]; then
  PACK_CACHE=0 NAME=gpu_select_mem STEPS=select=$N EXPORT=$SEL EXTRA="$B --stages select \
    --config.init_from=$SUB/susie_subprompt --config.data.seed=5 \
    --config.data.tasks=${SEL_TASKS:-('same_shape','pick_in_order_then_restore','same_texture','manipulate_old_neighbor')} \
    --config.data.refresh_every=$N --config.data.shuffled_ties=True --config.select.target=any_order \
    --config.model.selector.memory=True" \
    bash experiments/device/gpu_train.sh $(( $(left) - 10 )) > $OUT/select.txt 2>&1
  rm -f $OUT/gpu_select_mem.tar.part*
  cp runs/gpu_select_mem/select/logs/metrics.jsonl $OUT/select_metrics.jsonl 2>/dev/null
  cp $SEL/select/manifest.json $OUT/select_manifest.json 2>/dev/null
  tail -n 4 $OUT/select.txt
fi
if [ -d $SEL/select ] && [ $(left) -gt 120 ]; then
  PACK_CACHE=0 REL=$SEL TAG=selmem_ TASKS=$RSN EVAL_EXTRA="--config.ckpt.policy=releases/gpu_h100/policy" \
    bash experiments/device/gpu_eval.sh $(( $(left) - 5 )) 100 select_subprompt > $OUT/eval.txt 2>&1
  tail -n 20 $OUT/eval.txt | cut -c1-300
fi
if [ -f .state/eval/eval_selmem_select_subprompt.json ] && [ $(left) -gt 90 ]; then
  timeout $(( $(left) - 15 )) python3 -m experiments.diagnostics.selector_accuracy --config=experiments/configs/eval.py:gpu \
    --ckpt_dir $SEL --task $RSN --episodes 100 --seed 7 \
    --json $OUT/selector_accuracy.json 2>&1 | xla_quiet | grep selector_accuracy | cut -c1-700 | tee $OUT/acc.txt
fi
nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print(jax.__version__)"
echo "call took $(( $(date +%s) - T0 )) s"
