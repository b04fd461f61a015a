#!/usr/bin/env bash
# The bf16 learner against PyTorch's best on the same core, in adjacent runs (this VM's speed
# drifts within minutes, so only neighbours are compared; BENCHMARKS.md, "Learner speed"):
# each round runs `alsac bench learner` with learner.precision fp32 and bf16, then
# tools/pytorch_sac_update.py (the `lean` variant, the same work as the fused engine) in fp32
# and under bf16 autocast, for AL-SAC, LSTM-SAC and SAC (MLP), one thread, then AL-SAC on two.
#
# Usage: PY=/path/to/python-with-torch tools/compare_pytorch_bf16.sh [rounds] [seconds]
# Needs a release build (`cargo build --release -p alsac-launch`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
ROUNDS=${1:-3}
SECS=${2:-4}
ALSAC=target/release/alsac
[ -x "$ALSAC" ] || { echo "compare_pytorch_bf16: build $ALSAC first" >&2; exit 2; }
"$PY" -c "import torch" || { echo "compare_pytorch_bf16: $PY has no torch" >&2; exit 2; }
two=$(mktemp --suffix=.toml)
trap 'rm -f "$two"' EXIT
sed 's/^threads = 1$/threads = 2/' assets/configs/env1.toml >"$two"
rate() { "$PY" -c "import json,sys; print('%.3f' % json.load(sys.stdin)['updates_per_sec'])"; }
for case in "attn-lstm al-sac 1" "lstm lstm-sac 1" "mlp sac 1" "attn-lstm al-sac 2"; do
  read -r enc algo t <<<"$case"
  config=()
  [ "$t" = 2 ] && config=(--config "$two")
  for r in $(seq "$ROUNDS"); do
    f32=$("$ALSAC" bench learner --algo "$algo" "${config[@]}" --precision fp32 --seconds "$SECS" 2>&1 | tail -1 | awk '{print $2}')
    f16=$("$ALSAC" bench learner --algo "$algo" "${config[@]}" --precision bf16 --seconds "$SECS" 2>&1 | tail -1 | awk '{print $2}')
    p32=$("$PY" tools/pytorch_sac_update.py --encoder "$enc" --variant lean --threads "$t" --seconds "$SECS" 2>/dev/null | rate)
    p16=$("$PY" tools/pytorch_sac_update.py --encoder "$enc" --variant lean --threads "$t" --seconds "$SECS" --autocast bf16 2>/dev/null | rate)
    python3 -c "print('$enc threads=$t round=$r fused_fp32=$f32 fused_bf16=$f16 torch_fp32=$p32 torch_bf16=$p16 bf16/torch_bf16=%.2f bf16/torch_fp32=%.2f bf16/fp32=%.2f' % ($f16/$p16, $f16/$p32, $f16/$f32))"
  done
done
