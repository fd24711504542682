# One device call: one train_all run in its own workdir, beside others on the same card (MEMFRAC), for
# baselines and ablations. Resumes what a warm machine already has; a stage cut off by the call comes
# back as a partial release. Bundle: $OUT/$NAME.tar.part* (unpack: cat NAME.tar.part* | tar -xf -).
# usage: NAME=gpu_susie STEPS=susie=8000 EXTRA="--stages susie" [EXPORT=runs/gpu_release] \
#        bash experiments/device/gpu_train.sh SECONDS
T0=$(date +%s); CALL=${1:-560}; N=${NAME:?NAME=<workdir name under runs/>}; EXP=${EXPORT:-runs/${N}_release}
source experiments/device/setup.sh
mkdir -p .state/$N
left() { echo $(( CALL - ($(date +%s) - T0) )); }
M=$(python3 -c "print(max(0.5, ($(left) - 75) / 60))")
LOG=.state/$N/train_all_$(date +%H%M%S).log
timeout $(( $(left) - 40 )) python3 -m experiments.train_all --config=experiments/configs/train.py:gpu \
  --config.workdir=runs/$N --stage_steps ${STEPS:?STEPS=<stage>=<steps>,...} --minutes $M --resume \
  --export $EXP --noprogress ${EXTRA:-} 2>&1 | xla_quiet > $LOG
tail -n 12 $LOG | cut -c1-300
STAGES=$(echo $STEPS | tr ',' ' ' | sed 's/=[0-9]*//g')
for s in $STAGES; do
  if [ -d runs/$N/$s/ckpt ] && [ ! -d $EXP/$s ] && [ "$(left)" -gt 45 ]; then
    timeout 40 python3 -m experiments.export --ckpt runs/$N/$s/ckpt --out $EXP/${s}_partial > /dev/null 2>&1 \
      && echo "exported unfinished $s as $EXP/${s}_partial"
  fi
  [ -d $EXP/$s ] && rm -rf $EXP/${s}_partial
done
STAGES_OUT=$(for s in $STAGES; do ls -d $EXP/$s $EXP/${s}_partial 2>/dev/null; done)
tar -cf - .state/$N $STAGES_OUT runs/$N/*/logs 2>/dev/null | split -b 15M - $OUT/$N.tar.part
# The compile cache too, so that a later call on a FRESH machine of the same kind skips most of the
# 361-404 s before the first step (sessions 31-32): carry it back as .jaxcache_in/ (README).
[ "${PACK_CACHE:-1}" = 1 ] && [ "$(left)" -gt 20 ] && bash experiments/device/pack_cache.sh ${CACHE_PARTS:-4}
echo "$N call took $(( $(date +%s) - T0 )) s"
