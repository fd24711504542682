# One device call: MFU of the training updates at the gpu preset (issue 4's stage-2 target), one
# bench_train process per (UNet base width, per-device batch) so that each compile gets its own time
# limit. Widths other than the preset's 16 say whether a wider E would be compute-bound; they are not
# the released model.
# usage: bash experiments/device/bench_mfu.sh SECONDS "BATCHES" STAGES "BASES"
#   (default 560 "64 256" diffusion "16")
T0=$(date +%s); CALL=${1:-560}; BATCHES=${2:-"64 256"}; STAGES=${3:-diffusion}; BASES=${4:-16}
source experiments/device/setup.sh
left() { echo $(( CALL - ($(date +%s) - T0) )); }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
python3 -c "import sys,jax,flax; print(sys.version.split()[0], 'jax', jax.__version__, 'flax', flax.__version__, jax.devices())" 2>&1 | tail -1 | tee -a $OUT/gpu.txt
N=$(( $(echo $BATCHES | wc -w) * $(echo $BASES | wc -w) ))
for W in $BASES; do
  for B in $BATCHES; do
    L=$(( ($(left) - 20) / N )); N=$(( N - 1 )); [ $L -lt 60 ] && break 2
    timeout $L python3 -u -m experiments.bench_train --config=experiments/configs/train.py:gpu \
      --config.per_device_batch=$B --config.model.unet.base=$W --stages $STAGES --steps 10 \
      --json $OUT/bench_train_w${W}_b$B.json > $OUT/bench_train_w${W}_b$B.log 2>&1
    echo "base $W batch $B rc=$? at $(( $(date +%s) - T0 )) s"
    xla_quiet $OUT/bench_train_w${W}_b$B.log | tail -4 | cut -c1-250
  done
done
echo "call took $(( $(date +%s) - T0 )) s"
