# Session 54's plan for the next GPU session (not run yet: this session had 97 s of device time).
# Every call runs this; each phase is skipped once done and resumes where a call cut it (a warm machine
# keeps runs/, .state/ and the compile cache).
#  0. session 53's 8-task memory selector is unpacked from its tracked xz (its planner is the sub-prompt
#     planner, sha256 170e0369...).
#  1. a copy-pointer selector (model.selector.copy_pointer=True, session 54) grown onto that planner: a
#     fresh head (init_from a select release built with other switches: loop.load_init_from), the same
#     episodes and recipe as session 53's (data seed 5, ties shuffled, the set target, memory, 4000 steps
#     at batch 64). Its episodes come from the chain cache when a call made them already.
#  2. its closed loop, --method select_subprompt, every L1 task x eval seeds 0-2 x 100, as two
#     evaluations side by side, F = releases/gpu_h100/policy; merged into $OUT/eval_selc_L1_s012.json.
# usage: COTDIFF_GIT_COMMIT=<sha> [STEPS=4000] bash docs/results_data/cpu_2026-12-25_s54/gpu_call.sh SECONDS
CALL=${1:-585}; T0=$(date +%s); source experiments/device/setup.sh
left() { echo $(( CALL - ($(date +%s) - T0) )); }
SEL=runs/gpu_select_mem8_release; SELC=runs/gpu_select_copy8_release; N=${STEPS:-4000}
B="--config.model.abstract.spatial=True --config.model.unet.scene_concat=True \
  --config.model.unet.start_concat=True --config.model.unet.start_concat_words=('restore',)"
CC="--config.chain_cache=.state/chains"
ALL="('rearrange','rearrange_then_restore','same_texture','same_shape','manipulate_old_neighbor','pick_in_order_then_restore','sweep_without_exceeding','sweep_without_touching')"
SELDATA="--config.data.seed=5 --config.data.tasks=$ALL --config.data.refresh_every=$N --config.data.shuffled_ties=True"
EVAL_A=rearrange,rearrange_then_restore,sweep_without_exceeding,sweep_without_touching
EVAL_B=manipulate_old_neighbor,same_shape,pick_in_order_then_restore,same_texture
mkdir -p .state/chains
XZ=docs/results_data/h200_2026-12-25_s53/gpu_select_mem8_release.tar.xz
if [ ! -d $SEL/select ]; then tar -xJf $XZ && echo "unpacked $SEL from $XZ"; fi
if [ ! -d $SELC/select ] && [ $(left) -gt 150 ]; then
  PACK_CACHE=0 NAME=gpu_select_copy8 STEPS=select=$N EXPORT=$SELC EXTRA="$B $CC $SELDATA --stages select \
    --config.init_from=$SEL/select --config.select.target=any_order --config.model.selector.memory=True \
    --config.model.selector.copy_pointer=True" \
    bash experiments/device/gpu_train.sh $(( $(left) - 10 )) > $OUT/select.txt 2>&1
  tail -n 4 $OUT/select.txt
fi
if [ -d $SELC/select ] && [ $(left) -gt 120 ]; then
  ev() { MEMFRAC=0.4 PACK_CACHE=0 REL=$SELC TAG=$1 TASKS=$2 EVAL_EXTRA="--config.ckpt.policy=releases/gpu_h100/policy" \
    bash experiments/device/gpu_eval.sh $(( $(left) - 15 )) 100 select_subprompt; }
  ev selca_ $EVAL_A > .state/evalA.txt 2>&1 &
  ev selcb_ $EVAL_B > .state/evalB.txt 2>&1 & wait
  rm -f $OUT/eval_bundle*; cat .state/evalA.txt .state/evalB.txt | cut -c1-300 > $OUT/eval.txt
  tar -cf - .state/eval/*.json* .state/eval/*.log 2>/dev/null | split -b 15M - $OUT/eval_bundle.tar.part
  grep -E "rc=|pair|success" $OUT/eval.txt | tail -n 12
  A=.state/eval/eval_selca_select_subprompt.json; Bj=.state/eval/eval_selcb_select_subprompt.json
  [ -f $A ] && [ -f $Bj ] && python3 -m experiments.merge_evals $A $Bj --out $OUT/eval_selc_L1_s012.json 2>&1 | grep wrote
fi
nvidia-smi --query-gpu=name --format=csv,noheader; python3 -c "import jax; print(jax.__version__)"; du -sh .state/chains
echo "call took $(( $(date +%s) - T0 )) s"
