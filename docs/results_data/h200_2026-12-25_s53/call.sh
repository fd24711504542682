# Session 53: every device call runs this; each phase is skipped once done and resumes where a call cut
# it (a warm machine keeps runs/, .state/ and the compile cache).
#  1. session 47's gpu sub-prompt planner trained again (the released planner's E, 2000 steps as
#     susie_subprompt on data seed 4; its weights were never tracked). Beside it, while it rolls out and
#     compiles, two experiments.cache_chains processes make the episodes the later phases will want: its
#     own refresh 1, and the selector's episodes, into the chain cache .state/chains (new in session 53).
#  2. the step selector with memory (session 52's recipe: data seed 5, oracle ties shuffled, the set
#     target, batch 64) grown onto it, on all eight L1 tasks, STEPS (4000) steps; it reads its episodes
#     from the chain cache.
#  3. the closed loop --method select_subprompt on every L1 task x eval seeds 0-2 x 100, as two
#     evaluations side by side (the rearrange and sweep tasks; the reasoning ones), F = releases/gpu_h100/policy.
# From session 53's end on, the selector's release (which holds the sub-prompt planner's E as well) is
# tracked as gpu_select_mem8_release.tar.xz beside this script (sha256 of its params.npz 08a8a603...):
# it is unpacked into runs/ and phases 1-2 are skipped, so a call goes straight to the evaluation.
# usage: COTDIFF_GIT_COMMIT=<sha> [STEPS=4000] bash docs/results_data/h200_2026-12-25_s53/call.sh SECONDS
CALL=${1:-585}; T0=$(date +%s); source experiments/device/setup.sh
left() { echo $(( CALL - ($(date +%s) - T0) )); }
SUB=runs/gpu_subprompt_release; SEL=runs/gpu_select_mem8_release; N=${STEPS:-4000}
B="--config.model.abstract.spatial=True --config.model.unet.scene_concat=True \
  --config.model.unet.start_concat=True --config.model.unet.start_concat_words=('restore',)"
CC="--config.chain_cache=.state/chains"
ALL="('rearrange','rearrange_then_restore','same_texture','same_shape','manipulate_old_neighbor','pick_in_order_then_restore','sweep_without_exceeding','sweep_without_touching')"
SELDATA="--config.data.seed=5 --config.data.tasks=$ALL --config.data.refresh_every=$N --config.data.shuffled_ties=True"
EVAL_A=rearrange,rearrange_then_restore,sweep_without_exceeding,sweep_without_touching
EVAL_B=manipulate_old_neighbor,same_shape,pick_in_order_then_restore,same_texture
mkdir -p .state/chains
XZ=docs/results_data/h200_2026-12-25_s53/gpu_select_mem8_release.tar.xz
if [ ! -d $SEL/select ] && [ -f $XZ ]; then tar -xJf $XZ && echo "unpacked $SEL from $XZ"; fi
if [ ! -d $SEL/select ] && [ ! -d $SUB/susie_subprompt ]; then
  pre() { XLA_PYTHON_CLIENT_MEM_FRACTION=0.2 timeout $(( $(left) - 20 )) python3 -m experiments.cache_chains \
    --config=experiments/configs/train.py:gpu $CC "$@" 2>&1 | xla_quiet | grep -v warp; }
  pre --config.data.seed=4 --refreshes 1 > .state/pre_sub.txt &
  pre $SELDATA --refreshes 0 > .state/pre_sel.txt &
  MEMFRAC=0.45 PACK_CACHE=0 NAME=gpu_subprompt STEPS=susie_subprompt=2000 EXTRA="$B $CC --stages susie_subprompt \
    --config.init_from=releases/gpu_h100/diffusion --config.data.seed=4 --config.init_from_other_variant=True" \
    bash experiments/device/gpu_train.sh $(( $(left) - 10 )) > $OUT/subprompt.txt 2>&1
  wait; cat .state/pre_sub.txt .state/pre_sel.txt > $OUT/pre.txt
  rm -f $OUT/gpu_subprompt.tar.part*
  tar -cf $OUT/subprompt_info.tar runs/gpu_subprompt/susie_subprompt/logs $SUB/susie_subprompt/manifest.json 2>/dev/null
  tail -n 4 $OUT/subprompt.txt; cat $OUT/pre.txt
fi
if [ -d $SUB/susie_subprompt ] && [ ! -d $SEL/select ] && [ $(left) -gt 150 ]; then
  PACK_CACHE=0 NAME=gpu_select_mem8 STEPS=select=$N EXPORT=$SEL EXTRA="$B $CC $SELDATA --stages select \
    --config.init_from=$SUB/susie_subprompt --config.select.target=any_order --config.model.selector.memory=True" \
    bash experiments/device/gpu_train.sh $(( $(left) - 10 )) > $OUT/select.txt 2>&1
  tail -n 4 $OUT/select.txt
fi
if [ -d $SEL/select ] && [ $(left) -gt 120 ]; then
  ev() { MEMFRAC=0.4 PACK_CACHE=0 REL=$SEL TAG=$1 TASKS=$2 EVAL_EXTRA="--config.ckpt.policy=releases/gpu_h100/policy" \
    bash experiments/device/gpu_eval.sh $(( $(left) - 15 )) 100 select_subprompt; }
  ev sel8a_ $EVAL_A > .state/evalA.txt 2>&1 &
  ev sel8b_ $EVAL_B > .state/evalB.txt 2>&1 & wait
  rm -f $OUT/eval_bundle*; cat .state/evalA.txt .state/evalB.txt | cut -c1-300 > $OUT/eval.txt
  tar -cf - .state/eval/*.json* .state/eval/*.log 2>/dev/null | split -b 15M - $OUT/eval_bundle.tar.part
  grep -E "rc=|pair|success" $OUT/eval.txt | tail -n 12
  A=.state/eval/eval_sel8a_select_subprompt.json; Bj=.state/eval/eval_sel8b_select_subprompt.json
  [ -f $A ] && [ -f $Bj ] && python3 -m experiments.merge_evals $A $Bj --out $OUT/eval_sel8_L1_s012.json 2>&1 | grep wrote
fi
nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print(jax.__version__)"; du -sh .state/chains
echo "call took $(( $(date +%s) - T0 )) s"
