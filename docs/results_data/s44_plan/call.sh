# Session 44 (written; no machine started in 12 tries); it ran in session 45 (docs/results_data/h200_2026-12-24_s45). Every device call runs this (call 1 on a fresh machine, the rest warm). Two jobs side by
# side: (a) the SuSIE-style row alone (session 40's call.sh with RUNS=susie: 2000 stage-2 steps from the
# released planner on data seed 4, then its L1 evaluation), (b) the block-frame F under the released
# planner on the same L1 episodes as session 39's row. Both resume what an earlier call left.
# usage: COTDIFF_GIT_COMMIT=<sha> bash docs/results_data/s44_plan/call.sh SECONDS
CALL=${1:-575}
TL=rearrange_then_restore,rearrange,pick_in_order_then_restore,same_texture,same_shape,manipulate_old_neighbor,sweep_without_exceeding,sweep_without_touching
RUNS=susie bash docs/results_data/h100_2026-12-23_s40/call.sh $CALL &
# nice: on a fresh machine the SuSIE run's compile must not lose its CPUs to the evaluation's compiles
# (session 38 lost most of a call that way); the evaluation takes what is left.
( MEMFRAC=0.4 PACK_CACHE=0 REL=releases/gpu_h100 TAG=blockF_ TASKS=$TL \
    EVAL_EXTRA="--config.ckpt.policy=releases/gpu_h100_block/policy" \
    nice -n 19 bash experiments/device/gpu_eval.sh $(( CALL - 10 )) 100 cotdiff > $OUT/blockF.txt 2>&1 ) &
wait; ls -la $OUT; tail -n 4 $OUT/susie.txt $OUT/blockF.txt
