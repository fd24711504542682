# Session 46's FID of the step-matched CoTDiffusion twin (runs/gpu_cot4_release) against session 45's
# SuSIE-style planner, on the 2-core CPU: the same episodes, feature net and settings as
# docs/results_data/h200_2026-12-24_s45/fid.sh, whose SuSIE features (runs/s45_fid_susie_e16.npz) it reuses.
# Needs runs/gpu_cot4_release (not committed: 5.3 MB, sha256 in cot4_manifest.json) and runs/metric_nets_gpu39.
set -x
D=docs/results_data/h200_2026-12-24_s46; N=runs/metric_nets_gpu39; E=${E:-16}
C="--config=experiments/configs/eval.py:gpu --task all --episodes $E --batch $E --metric_nets $N --bootstrap 500"
python3 -m experiments.fidelity $C --ckpt_dir runs/gpu_cot4_release --label cotdiff_cot4 \
  --json $D/fidelity_cot4_e$E.json --features_out runs/s46_fid_cot4_e$E.npz > logs_s46/fid_cot4.log 2>&1
python3 -m experiments.compare runs/s46_fid_cot4_e$E.npz runs/s45_fid_susie_e$E.npz --labels cot4,susie --boot 1000 \
  --json $D/compare_fid_cot4_vs_susie_e$E.json > logs_s46/fid_compare.log 2>&1
python3 -m experiments.compare runs/s46_fid_cot4_e$E.npz runs/s45_fid_rel_e$E.npz --labels cot4,release --boot 1000 \
  --json $D/compare_fid_cot4_vs_rel_e$E.json > logs_s46/fid_compare_rel.log 2>&1
