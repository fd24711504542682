# Session 45's FID of the SuSIE-style row against the released planner, on the 2-core CPU, code of 8e66851.
# Needs runs/gpu_susie_release (the SuSIE-style export; not committed: 5.3 MB, sha256 in susie_manifest.json)
# and runs/metric_nets_gpu39, a copy of docs/results_data/h100_2026-12-23_s39/metric_nets_gpu. The session
# ran the two fidelity commands side by side (about 60 min), then the compare.
set -x
D=docs/results_data/h200_2026-12-24_s45; N=runs/metric_nets_gpu39; E=${E:-16}
C="--config=experiments/configs/eval.py:gpu --task all --episodes $E --batch $E --metric_nets $N --bootstrap 500"
python3 -m experiments.fidelity $C --ckpt_dir runs/gpu_susie_release --method susie --label susie \
  --json $D/fidelity_susie_e$E.json --features_out runs/s45_fid_susie_e$E.npz > logs_s45/fid_susie.log 2>&1
python3 -m experiments.fidelity $C --ckpt_dir releases/gpu_h100 --label cotdiff \
  --json $D/fidelity_rel_e$E.json --features_out runs/s45_fid_rel_e$E.npz > logs_s45/fid_rel.log 2>&1
python3 -m experiments.compare runs/s45_fid_susie_e$E.npz runs/s45_fid_rel_e$E.npz --labels susie,cotdiff --boot 1000 \
  --json $D/compare_fid_susie_vs_rel_e$E.json > logs_s45/fid_compare.log 2>&1
