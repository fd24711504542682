# Session 38: the released planner against session 34's on the two sweep tasks, side by side on the 2-core CPU, float32
cd "$(git rev-parse --show-toplevel)" && mkdir -p logs_s38 runs/cpu_sweeps
for p in rel:releases/gpu_h100 gate:runs/gate_rel; do
  n=${p%%:*}; dir=${p#*:}
  python3 -m experiments.evaluate --config=experiments/configs/eval.py:gpu --ckpt_dir $dir \
    --task sweep_without_exceeding,sweep_without_touching --episodes 100 --seeds 0,1,2 --batch 100 --method cotdiff \
    --json runs/cpu_sweeps/eval_$n.json --resume --no_progress > logs_s38/cpu_sweeps_$n.log 2>&1 &
done
wait
