# Session 52: the closed loop of v10 (rsn_select10.sh) on the reasoning family, F = the tiny reasoning
# release's; SEEDS=0 first, then SEEDS=1,2 (each run resumes its JSON).
set -e
python -m experiments.evaluate --ckpt_dir runs/rsn_select10_release --config.ckpt.policy=releases/cpu_tiny_reasoning/policy \
  --task family:reasoning --episodes 100 --seeds ${SEEDS:-0} --batch 100 --method select_subprompt \
  --json logs_s52/eval_rsn_select10_s${SEEDS:-0}.json --records logs_s52/rec_select10 --resume --no_progress
