set -e
T0=$(date +%s)
python -m experiments.evaluate --ckpt_dir runs/rsn_subprompt_release --config.ckpt.policy=releases/cpu_tiny_reasoning/policy \
  --task family:reasoning --episodes 100 --seeds 0 --batch 100 --method susie_subprompt_plan \
  --json logs_s47/rsn_subprompt_plan_eval_s0.json --resume --no_progress > logs_s47/rsn_subprompt_plan_eval_s0.log 2>&1
echo "reasoning seed 0 at $(( $(date +%s) - T0 )) s"
python -m experiments.evaluate --ckpt_dir runs/rea_subprompt_release --task rearrange --episodes 100 --seeds 0,1,2 --batch 100 \
  --method susie_subprompt_plan --json logs_s47/rea_subprompt_plan_eval.json --resume --no_progress > logs_s47/rea_subprompt_plan_eval.log 2>&1
echo "rearrange at $(( $(date +%s) - T0 )) s"
