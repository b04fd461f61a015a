#!/usr/bin/env bash
# Adjacent runs of the fused learner and the PyTorch reference (tools/pytorch_sac_update.py),
# both variants, with the ratio of each round: this VM's speed drifts within minutes, so only
# ratios of neighbours are comparable (BENCHMARKS.md, "Learner speed").
#
# Usage: PY=/path/to/python-with-torch tools/compare_pytorch.sh [rounds] [seconds]
# Needs a release build (`cargo build --release -p alsac-launch`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
ROUNDS=${1:-6}
SECS=${2:-4}
ALSAC=target/release/alsac
[ -x "$ALSAC" ] || { echo "compare_pytorch: build $ALSAC first" >&2; exit 2; }
"$PY" -c "import torch" || { echo "compare_pytorch: $PY has no torch" >&2; exit 2; }
two=$(mktemp --suffix=.toml)
trap 'rm -f "$two"' EXIT
sed 's/^threads = 1$/threads = 2/' assets/configs/env1.toml >"$two"
rate() { "$PY" -c "import json,sys; print('%.3f' % json.load(sys.stdin)['updates_per_sec'])"; }
for enc in attn-lstm mlp; do
  algo=$([ "$enc" = mlp ] && echo sac || echo al-sac)
  for t in 1 2; do
    [ "$enc" = mlp ] && [ "$t" = 2 ] && continue
    config=()
    [ "$t" = 2 ] && config=(--config "$two")
    for r in $(seq "$ROUNDS"); do
      f=$("$ALSAC" bench learner --algo "$algo" "${config[@]}" --seconds "$SECS" 2>&1 | tail -1 | awk '{print $2}')
      p=$("$PY" tools/pytorch_sac_update.py --encoder "$enc" --variant plain --threads "$t" --seconds "$SECS" 2>/dev/null | rate)
      l=$("$PY" tools/pytorch_sac_update.py --encoder "$enc" --variant lean --threads "$t" --seconds "$SECS" 2>/dev/null | rate)
      python3 -c "print('$enc threads=$t round=$r fused=$f plain=$p lean=$l fused/plain=%.2f fused/lean=%.2f' % ($f/$p, $f/$l))"
    done
  done
done
