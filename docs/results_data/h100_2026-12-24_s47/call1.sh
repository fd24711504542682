# Session 47, call 1 (fresh machine): cuDNN's attention against XLA's on the card (the GPU-only test),
# then the gpu-preset SuSIE + sub-prompts row (train 2000 steps, then its L1 evaluation as far as the call
# goes). If the attention test fails, the run trains on XLA's attention instead of the preset's cuDNN.
# (As run, the test was skipped, not passed: tests/conftest.py pins the suite to the CPU; see
# experiments/device/check_kernels.sh.)
# usage: COTDIFF_GIT_COMMIT=<sha> bash docs/results_data/h100_2026-12-24_s47/call1.sh SECONDS
T0=$(date +%s); CALL=${1:-570}; source experiments/device/setup.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
python3 -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())"
timeout 150 python3 -m pytest -q -p no:cacheprovider tests/test_models.py -k "cudnn or fused" > $OUT/pytest_cudnn.txt 2>&1
RC=$?; tail -5 $OUT/pytest_cudnn.txt; echo "pytest rc=$RC at $(( $(date +%s) - T0 )) s"
[ $RC -eq 0 ] || export XFLAGS="--config.model.unet.attn_impl=xla"
RUNS=subprompt bash docs/results_data/h100_2026-12-23_s40/call.sh $(( CALL - ($(date +%s) - T0) ))
tail -25 $OUT/subprompt.txt; echo "call took $(( $(date +%s) - T0 )) s"
