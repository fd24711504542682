# One device call: train_all until the call's budget (resuming what the machine already has), bundle
# results; once every stage is done, the training benchmark with the time that is left.
# usage: bash experiments/device/gpu_run.sh SECONDS_FOR_THIS_CALL TRAIN_BUDGET_SECONDS_TOTAL
#        STEPS=policy=N,align=N,diffusion=N,abstract=N bash ...   (explicit stage steps instead of plan_steps)
#        EXTRA="--stages align,diffusion --config.data.tasks=(...)" bash ...   (more train_all flags)
T0=$(date +%s); CALL=${1:-560}; TB=${2:-1300}
source experiments/device/setup.sh
mkdir -p .state
left() { echo $(( CALL - ($(date +%s) - T0) )); }
if [ ! -f .state/gpu.txt ]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee .state/gpu.txt
  python3 -c "import sys,jax,flax,optax,orbax.checkpoint as o,chex,mujoco,numpy,ml_collections; from mujoco import mjx; print(sys.version.split()[0], 'jax',jax.__version__,'flax',flax.__version__,'optax',optax.__version__,'orbax',o.__version__,'chex',chex.__version__,'mujoco',mujoco.__version__,'numpy',numpy.__version__, jax.devices())" 2>&1 | tee -a .state/gpu.txt
fi
if [ "${BENCH_ENV:-0}" = 1 ] && [ ! -f .state/bench_env_gpu.json ]; then  # measured on an H200 (docs/benchmarks.md)
  timeout 200 python3 -m experiments.bench_env --families rearrange,reasoning,constraints --batch_sizes 256,1024 --repeats 2 --json .state/bench_env_gpu.json > .state/bench_env.log 2>&1; echo "bench_env rc=$?"
  xla_quiet .state/bench_env.log | tail -14
fi
# Stage steps sized for TB seconds of training from the H100 step times of session 4 (plan_steps.py),
# or from a bench_train JSON of this machine when one exists.
[ -n "${STEPS:-}" ] && [ ! -f .state/steps.txt ] && echo "$STEPS" > .state/steps.txt
[ -f .state/steps.txt ] || python3 experiments/device/plan_steps.py .state/bench_train_gpu.json $TB > .state/steps.txt
echo "stage steps: $(cat .state/steps.txt); $(left) s left in this call"
M=$(python3 -c "print(max(0.5, ($(left) - 75) / 60))")
timeout $(( $(left) - 40 )) python3 -m experiments.train_all --config=experiments/configs/train.py:gpu --config.workdir=runs/gpu \
  --stage_steps $(cat .state/steps.txt) --minutes $M --resume --export runs/gpu_release --noprogress ${EXTRA:-} 2>&1 \
  | xla_quiet > .state/train_all_$(date +%H%M%S).log
LAST="$(ls -t .state/train_all_*.log | head -1)"
tail -n 30 "$LAST" | cut -c1-300
# bench_train compiles every stage afresh (session 4: the diffusion stage needed more than 170 s), so it
# runs only after training, with what is left of the call.
if grep -q "all stages done" "$LAST" && [ ! -f .state/bench_done ] && [ "$(left)" -gt 200 ]; then
  timeout $(( $(left) - 60 )) python3 -u -m experiments.bench_train --config=experiments/configs/train.py:gpu --stages policy,align,diffusion --json .state/bench_train_gpu.json > .state/bench_train.log 2>&1; echo "bench_train rc=$?"
  xla_quiet .state/bench_train.log | tail -6; touch .state/bench_done
fi
# A stage cut short by the machine's budget still comes back: its latest checkpoint as a release marked
# partial (the manifest records its step), so the last call of a session is never lost.
for s in policy diffusion abstract; do
  if [ -d runs/gpu/$s/ckpt ] && [ ! -d runs/gpu_release/$s ] && [ "$(left)" -gt 45 ]; then
    timeout 40 python3 -m experiments.export --ckpt runs/gpu/$s/ckpt --out runs/gpu_release/${s}_partial > /dev/null 2>&1 \
      && echo "exported unfinished $s as runs/gpu_release/${s}_partial"
  fi
done
# A stage that finished makes its partial export stale; dropping it keeps the bundle small.
for s in policy diffusion abstract; do [ -d runs/gpu_release/$s ] && rm -rf runs/gpu_release/${s}_partial; done
# In 15 MiB parts: a file over 16 MiB does not come back at all (session 11 lost a 19.8 MB bundle).
# Unpack here with: cat bundle.tar.part* | tar -xf -
tar -cf - .state runs/gpu_release runs/gpu/*/logs runs/gpu/oracle_stats.json 2>/dev/null | split -b 15M - $OUT/bundle.tar.part
bash experiments/device/pack_cache.sh 4; ls -la $OUT
echo "call took $(( $(date +%s) - T0 )) s"
