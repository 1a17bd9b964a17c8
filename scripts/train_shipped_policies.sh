#!/bin/bash
# Retrain the nine shipped policies (docs/policies.md, "Shipped checkpoints"): three methods x seeds 1-3,
# the cpu preset, 4000 steps of behaviour cloning then MPUR (200 steps through the CFM / CFM-KM, 800
# through the DFM-KM), closed-loop validation on 6 val egos at the hand-over and at the end.  Two runs at
# a time, one thread each (~11 min per run on one core of the 2-core machine: ~1 h for all nine).
#
#   scripts/train_shipped_policies.sh DATASET OUT_DIR [JOBS]
#   cp OUT_DIR/cfm-km-pl-s1/model.safetensors ppuu/assets/policy/cfm-km-pl-cpu-s1.safetensors   # and .json
#
# A killed run resumes when the script is run again (each run directory holds its state).
set -euo pipefail
data=${1:?usage: $0 DATASET OUT_DIR [JOBS]}
out=${2:?usage: $0 DATASET OUT_DIR [JOBS]}
jobs=${3:-2}
root=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-$root/.venv/bin/python}
mkdir -p "$out"
run() {
  local m=$1 s=$2 fm steps
  case $m in
    cfm-pl) fm=cfm-cpu; steps=4200 ;;
    cfm-km-pl) fm=cfm-km-cpu; steps=4200 ;;
    dfm-km-pl) fm=dfm-km-cpu; steps=4800 ;;
  esac
  "$py" "$root/scripts/train_policy.py" --method "$m" --fm "$fm" --preset cpu --seed "$s" \
    --data "$data" --out "$out/$m-s$s" --steps "$steps" --imitation-steps 4000 --threads 1 --quiet \
    --closed-loop 6 --closed-loop-every 4000 \
    --check-batch "$root/ppuu/assets/policy/check-batch.safetensors" > "$out/$m-s$s.log" 2>&1
  echo "$m seed $s: $(tail -n 1 "$out/$m-s$s.log")"
}
export -f run
export data out root py
printf '%s\n' "cfm-pl 1" "cfm-km-pl 1" "cfm-pl 2" "cfm-km-pl 2" "cfm-pl 3" "cfm-km-pl 3" \
  "dfm-km-pl 1" "dfm-km-pl 2" "dfm-km-pl 3" | xargs -P "$jobs" -L 1 bash -c 'run "$0" "$1"'
