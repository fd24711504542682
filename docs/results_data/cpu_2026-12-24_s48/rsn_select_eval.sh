# usage: REL=runs/rsn_select_release OUT=logs_s48/rsn_select_eval_s0.json SEEDS=0 bash logs_s48/rsn_select_eval.sh
python -m experiments.evaluate --ckpt_dir ${REL:-runs/rsn_select_release} --config.ckpt.policy=releases/cpu_tiny_reasoning/policy \
    --task family:reasoning --episodes 100 --seeds ${SEEDS:-0} --batch 100 --method select_subprompt \
    --json ${OUT:-logs_s48/rsn_select_eval_s0.json} --resume --no_progress
