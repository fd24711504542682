# One device call: bench once per machine, then train_all until the call's budget, then bundle results.
# usage: bash experiments/device/gpu_run.sh SECONDS_FOR_THIS_CALL TRAIN_BUDGET_SECONDS_TOTAL
T0=$(date +%s); CALL=${1:-560}; TB=${2:-780}
source experiments/device/setup.sh
mkdir -p .state
left() { echo $(( CALL - ($(date +%s) - T0) )); }
if [ ! -f .state/bench_done ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee .state/gpu.txt
  python3 -c "import sys,jax,flax,optax,orbax.checkpoint as o,chex,mujoco,numpy,ml_collections; from mujoco import mjx; print(sys.version.split()[0], 'jax',jax.__version__,'flax',flax.__version__,'optax',optax.__version__,'orbax',o.__version__,'chex',chex.__version__,'mujoco',mujoco.__version__,'numpy',numpy.__version__, jax.devices())" 2>&1 | tee -a .state/gpu.txt
  timeout 200 python3 -u -m experiments.bench_train --config=experiments/configs/train.py:gpu --stages policy,diffusion,align --json .state/bench_train_gpu.json > .state/bench_train.log 2>&1; echo "bench_train rc=$?"
  xla_quiet .state/bench_train.log | tail -6
  if [ "${BENCH_ENV:-0}" = 1 ]; then  # measured once on an H200 (docs/benchmarks.md); BENCH_ENV=1 repeats it
    timeout 200 python3 -m experiments.bench_env --families rearrange --batch_sizes 1024,4096 --repeats 2 --json .state/bench_env_gpu.json > .state/bench_env.log 2>&1; echo "bench_env rc=$?"
    xla_quiet .state/bench_env.log | tail -14
  fi
  touch .state/bench_done
fi
if [ ! -f .state/steps.txt ]; then
  python3 experiments/device/plan_steps.py .state/bench_train_gpu.json $TB > .state/steps.txt || echo "policy=3000,align=1500,diffusion=6000,abstract=3000" > .state/steps.txt
fi
echo "stage steps: $(cat .state/steps.txt); $(left) s left in this call"
M=$(python3 -c "print(max(0.5, ($(left) - 75) / 60))")
timeout $(( $(left) - 40 )) python3 -m experiments.train_all --config=experiments/configs/train.py:gpu --config.workdir=runs/gpu \
  --stage_steps $(cat .state/steps.txt) --minutes $M --resume --export runs/gpu_release --noprogress 2>&1 \
  | xla_quiet > .state/train_all_$(date +%H%M%S).log
tail -n 30 "$(ls -t .state/train_all_*.log | head -1)" | cut -c1-300
tar -cf $OUT/bundle.tar .state runs/gpu_release runs/gpu/*/logs runs/gpu/oracle_stats.json 2>/dev/null
bash experiments/device/pack_cache.sh 4; ls -la $OUT
echo "call took $(( $(date +%s) - T0 )) s"
