# One device call: stage 2's update at the gpu preset under each parameter-compatible speed-up, one
# bench_train process per variant, one after another on the same card (ratios side by side):
#   before      the update before session 44 (every gradient computed, frozen ones dropped), reference kernels
#   skip        frozen parts behind stop_gradient (since session 44), reference kernels (conv stem, XLA attention)
#   stem        skip + V's fused stem and patchify (model.vision.stem_impl=fused)
#   attn        skip + E's attention through cuDNN's fused kernel (model.unet.attn_impl=cudnn)
#   both        skip + stem + attn: the gpu preset's default since session 46
#   wide        skip with E 8x wider (unet.base 16 -> 128; not the gpu preset's model, and not
#               parameter-compatible), reference kernels, batch 32 whatever BATCH says: what MFU the same
#               stack reaches when E's FLOPs sit in wide layers (291 model GFLOP an example against 7.3)
# MFU is bench_train's: model FLOPs counted on the reference path (cotdiff_jax/train/flops.py).
# usage: bash experiments/device/bench_speedups.sh SECONDS [BATCH] ["VARIANTS"]   (default 256, the first five)
T0=$(date +%s); CALL=${1:-450}; B=${2:-256}; VARIANTS=${3:-"before skip stem attn both"}   # wide on request
source experiments/device/setup.sh; mkdir -p .state
left() { echo $(( CALL - ($(date +%s) - T0) )); }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
REF="--config.model.vision.stem_impl=conv --config.model.unet.attn_impl=xla"
flags_of() {
  case $1 in
    before) echo "--frozen_grads compute $REF";;
    skip) echo "$REF";;
    stem) echo "--config.model.vision.stem_impl=fused --config.model.unet.attn_impl=xla";;
    attn) echo "--config.model.vision.stem_impl=conv --config.model.unet.attn_impl=cudnn";;
    both) echo "--config.model.vision.stem_impl=fused --config.model.unet.attn_impl=cudnn";;
    wide) echo "--config.model.unet.base=128 --config.per_device_batch=32 $REF";;   # 40x the FLOPs an example
    *) echo "unknown variant $1" >&2; return 1;;
  esac
}
N=$(echo $VARIANTS | wc -w)
for v in $VARIANTS; do
  F=$(flags_of $v) || exit 2
  # Each later variant keeps 100 s in reserve and an early one may use the rest: compiles range from
  # 71 s (skip) to 190 s (before) on a fresh H200 (session 45), so an even split starved the slow ones.
  N=$(( N - 1 )); L=$(( $(left) - 15 - 100 * N )); [ $L -lt 45 ] && { echo "no time left for $v"; break; }
  timeout $L python3 -u -m experiments.bench_train --config=experiments/configs/train.py:gpu \
    --config.per_device_batch=$B --stages diffusion --steps 10 $F --json $OUT/speedup_$v.json \
    > .state/speedup_$v.log 2>&1
  echo "$v rc=$? at $(( $(date +%s) - T0 )) s"; xla_quiet .state/speedup_$v.log | grep -E "diffusion|Error|error" | tail -3 | cut -c1-250
done
cat .state/speedup_*.log > $OUT/speedup_logs.txt; echo "call took $(( $(date +%s) - T0 )) s"
