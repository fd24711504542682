# Session 54: the closed loop of v11 / v12 (rsn_select11.sh, rsn_select12.sh) on the reasoning family,
# exactly as session 52's v10 (docs/results_data/cpu_2026-12-25_s52/rsn_select10_eval.sh, stall-gated
# memory), so that experiments.compare pairs them episode by episode with
# docs/results_data/cpu_2026-12-25_s52/eval_rsn_select10_gated_s012.json.
# usage: V=11 [TASKS=family:reasoning] [SEEDS=0,1,2] bash docs/results_data/cpu_2026-12-25_s54/rsn_select_eval.sh
set -e
mkdir -p logs_s54
python -m experiments.evaluate --ckpt_dir runs/rsn_select${V}_release --config.ckpt.policy=releases/cpu_tiny_reasoning/policy \
  --task ${TASKS:-family:reasoning} --episodes 100 --seeds ${SEEDS:-0,1,2} --batch 100 --method select_subprompt \
  --json logs_s54/eval_rsn_select${V}_${TAG:-rsn}_s012.json --records logs_s54/rec_select${V} --resume --no_progress
