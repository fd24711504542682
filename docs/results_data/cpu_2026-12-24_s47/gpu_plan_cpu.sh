# Session 47: the gpu-preset sub-prompt planner (runs/gpu_subprompt_release) on pick_in_order_then_restore,
# eval seed 0, on the 2-core CPU (float32): re-planned and decomposed in advance, side by side.
for M in susie_subprompt susie_subprompt_plan; do
  python -m experiments.evaluate --config=experiments/configs/eval.py:gpu --ckpt_dir runs/gpu_subprompt_release \
    --task pick_in_order_then_restore --episodes 100 --seeds 0 --batch 50 --method $M \
    --json logs_s47/gpu_pio_${M}_s0.json --resume --no_progress > logs_s47/gpu_pio_${M}_s0.log 2>&1 &
done
wait
