python -m experiments.evaluate --ckpt_dir runs/rsn_susie_release --config.ckpt.policy=releases/cpu_tiny_reasoning/policy \
    --task family:reasoning --episodes 100 --seeds 0,1,2 --batch 100 --method susie --json logs_s44/rsn_susie_s012_eval.json --resume --no_progress > logs_s44/rsn_susie_eval.log 2>&1 &
python -m experiments.evaluate --ckpt_dir releases/cpu_tiny_reasoning --task family:reasoning \
    --episodes 100 --seeds 0,1,2 --batch 100 --method cotdiff --json logs_s44/rsn_cotdiff_rel_s012_eval.json --resume --no_progress > logs_s44/rsn_cotdiff_eval.log 2>&1 &
wait
