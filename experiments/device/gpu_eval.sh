# One device call: closed-loop L1 evaluation of the released models, methods in priority order. A method
# cut off by the call's end keeps its finished (task, seed) pairs in .state/eval/eval_<m>.json.partial;
# the next call on the same warm machine (or one carrying that file back) resumes from them.
# usage: [REL=runs/gpu_release TAG= EVAL_EXTRA= TASKS=all] bash experiments/device/gpu_eval.sh SECONDS EPISODES "method1 ..."
#   REL: the folder of releases to evaluate; TAG: a prefix of the JSON names (another planner's rows);
#   EVAL_EXTRA: more evaluate flags, e.g. "--config.planner.gate=0.5" (give such a row its own TAG).
#   TASKS: evaluate's --task (a comma list runs in its order: the pairs that matter first).
T0=$(date +%s); CALL=${1:-540}; EP=${2:-100}; METHODS=${3:-"oracle_subgoal cotdiff abstract"}
source experiments/device/setup.sh
REL=${REL:-runs/gpu_release}; TAG=${TAG:-}; EVAL_EXTRA=${EVAL_EXTRA:-}
mkdir -p .state/eval
left() { echo $(( CALL - ($(date +%s) - T0) )); }
for m in $METHODS; do
  L=$(( $(left) - 40 )); [ $L -lt 60 ] && break
  # A stage that training could only bring back unfinished is evaluated as it is (its manifest says the
  # step), named through the eval config's ckpt paths so that the release dir stays as train_all wrote it.
  P=diffusion; case $m in susie*) P=$m;; select*) P=select;; esac
  CKPT=""
  for pair in $P:planner abstract:abstract policy:policy; do   # <stage>:<eval ckpt key>
    s=${pair%%:*}; r=$REL/${s}_partial
    [ ! -d $REL/$s ] && [ -d $r ] && CKPT="$CKPT --config.ckpt.${pair#*:}=$r"
  done
  timeout $L python3 -m experiments.evaluate --config=experiments/configs/eval.py:gpu --ckpt_dir $REL \
    --task ${TASKS:-all} --episodes $EP --seeds 0,1,2 --batch $EP --method $m --json .state/eval/eval_$TAG$m.json --resume --no_progress $CKPT $EVAL_EXTRA \
    > .state/eval/eval_$TAG$m.log 2>&1; echo "$m rc=$? at $(( $(date +%s) - T0 )) s"
  xla_quiet .state/eval/eval_$TAG$m.log | tail -16 | cut -c1-250
done
# The compile cache too, so that a later call on a FRESH machine of the same kind skips most of the
# 361-404 s before the first step (sessions 31-32): carry it back as .jaxcache_in/ (README).
[ "${PACK_CACHE:-1}" = 1 ] && [ "$(left)" -gt 20 ] && bash experiments/device/pack_cache.sh ${CACHE_PARTS:-4}
# unpack here with: cat eval_bundle.tar.part* | tar -xf -
tar -cf - .state/eval | split -b 15M - $OUT/eval_bundle${TAG}.tar.part; echo "call took $(( $(date +%s) - T0 )) s"
