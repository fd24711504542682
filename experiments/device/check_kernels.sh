# The GPU-only kernel tests (cuDNN attention against XLA's, values and gradients) on the card.
# tests/conftest.py pins the suite to the CPU unless JAX_PLATFORMS is set, and a skipped test exits 0,
# which is how session 47's check passed without running; so this sets JAX_PLATFORMS=cuda and fails
# on a skip as on a failure. usage: bash experiments/device/check_kernels.sh   (exit 0 = ran and passed)
source experiments/device/setup.sh
JAX_PLATFORMS=cuda timeout 300 python3 -m pytest -q -p no:cacheprovider tests/test_models.py -k cudnn -rs \
  > ${OUT:-/tmp}/kernel_tests.txt 2>&1
RC=$?; tail -4 ${OUT:-/tmp}/kernel_tests.txt
if [ $RC -ne 0 ] || grep -q -i skipped ${OUT:-/tmp}/kernel_tests.txt; then
  echo "check_kernels: FAILED or SKIPPED (rc $RC): keep unet.attn_impl=xla until this passes"; exit 1
fi
echo "check_kernels: passed on $(nvidia-smi --query-gpu=name --format=csv,noheader)"
