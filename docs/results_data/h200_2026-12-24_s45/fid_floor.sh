# The still planner's anchor on fidelity's reference set (eval seed 0) and other episodes (seed 1), then each
# planner against it, paired. Run after fid.sh's two fidelity commands.
D=docs/results_data/h200_2026-12-24_s45
while pgrep -f "method susie" > /dev/null; do sleep 20; done
python3 -m experiments.diagnostics.fid_floor --ckpt_dir releases/gpu_h100 --task all --episodes 16 --batch 16 \
  --metric_nets runs/metric_nets_gpu39 --seeds 1 --features_out runs/s45_fid_still_e16.npz \
  --json $D/fid_floor_e16.json > logs_s45/floor.log 2>&1
while pgrep -f "label cotdiff" > /dev/null; do sleep 20; done
for a in susie rel; do python3 -m experiments.compare runs/s45_fid_${a}_e16.npz runs/s45_fid_still_e16.npz --labels $a,still \
  --boot 1000 --json $D/compare_fid_${a}_vs_still_e16.json > logs_s45/fid_compare_${a}_still.log 2>&1; done
