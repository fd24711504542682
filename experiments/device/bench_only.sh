source experiments/device/setup.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/gpu.txt
python3 -c "import sys,jax,flax,optax,mujoco; print(sys.version.split()[0], 'jax',jax.__version__,'flax',flax.__version__,'optax',optax.__version__,'mujoco',mujoco.__version__, jax.devices())" 2>&1 | tail -1 | tee -a $OUT/gpu.txt
timeout 130 python3 -m experiments.bench_train --config=experiments/configs/train.py:gpu --json $OUT/bench_train_gpu.json > $OUT/bench_train.log 2>&1; echo "bench_train rc=$?"
xla_quiet $OUT/bench_train.log | tail -5
timeout 170 python3 -m experiments.bench_env --families rearrange --batch_sizes 4096 --repeats 2 --json $OUT/bench_env_gpu.json > $OUT/bench_env.log 2>&1; echo "bench_env rc=$?"
xla_quiet $OUT/bench_env.log | tail -12
