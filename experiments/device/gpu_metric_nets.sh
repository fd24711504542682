# One device call: the frozen metric nets (feature net, position probe, prompt-image contrastive model)
# trained on on-device oracle rollouts, into runs/$NAME; bundle $OUT/$NAME.tar.part* (unpack: cat
# NAME.tar.part* | tar -xf -). Each net is frozen as soon as it is validated, so a call cut off keeps the
# nets it finished: the next call trains the rest with EXTRA="--nets probe,contrastive" (say).
# usage: [NAME=metric_nets_gpu PRESET=gpu EXTRA=] bash experiments/device/gpu_metric_nets.sh SECONDS
T0=$(date +%s); CALL=${1:-560}; N=${NAME:-metric_nets_gpu}
source experiments/device/setup.sh
mkdir -p .state/$N
left() { echo $(( CALL - ($(date +%s) - T0) )); }
LOG=.state/$N/train_metric_nets_$(date +%H%M%S).log
timeout $(( $(left) - 25 )) python3 -m experiments.train_metric_nets --preset ${PRESET:-gpu} --out runs/$N \
  ${EXTRA:-} 2>&1 | xla_quiet > $LOG
echo "train_metric_nets rc=${PIPESTATUS[0]} at $(( $(date +%s) - T0 )) s"
grep -E "^\[(data|features|probe|contrastive)\]" $LOG | grep -v " step " | tail -n 20 | cut -c1-400
for n in features probe contrastive; do grep "^\[$n\] step " $LOG | tail -n 1 | cut -c1-200; done
grep -E "Error|error:" $LOG | tail -n 3 | cut -c1-300
tar -cf - .state/$N runs/$N 2>/dev/null | split -b 15M - $OUT/$N.tar.part
echo "$N call took $(( $(date +%s) - T0 )) s"
