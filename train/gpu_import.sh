#!/usr/bin/env bash
# train/gpu_import.sh RESULTS [TEST_DIR] [TRAIN_DATA]: what comes back from train/gpu_run.sh,
# made a model here and judged.
#
#   1. export RESULTS/checkpoint.pt with this machine's torch (Debian's 1.13; the GPU machine's
#      own export, RESULTS/model.onnx, is the fallback) into RESULTS/here/model.onnx, checked
#      against torch by onnxruntime;
#   2. `x2c eval` loads it through the regress stage's contract check and scores it on TEST_DIR
#      (default test-s2, rendered here as BENCHMARKS says if missing), beside the shipped v8 on
#      the same data, RT and MEAN from TRAIN_DATA (default: the test set's own train split);
#   3. prints the shipping rule: the new model's 95 % CI must lie below v8's.
set -euo pipefail
cd "$(dirname "$0")/.."
RES=${1:?usage: train/gpu_import.sh RESULTS [TEST_DIR] [TRAIN_DATA]}
TEST=${2:-test-s2}
TRAIN=${3:-}
PY=${X2C_PYTHON:-.x2c/venv/bin/python}
X2C=${X2C_BIN:-target/release/x2c}
[[ -x $X2C ]] || X2C=.gpu/x2c
HERE=$RES/here
mkdir -p "$HERE"

PYTHONPATH=train "$PY" -m x2c_train export --checkpoint "$RES/checkpoint.pt" --out "$HERE/model.onnx"
# The landmark baselines are the shipped ones (they read landmarks, not the model).
cp models/x2c-default.lmkc.onnx "$HERE/model.lmkc.onnx"
cp models/x2c-default.lmkc-q8.onnx "$HERE/model.lmkc-q8.onnx"
if [[ ! -f $TEST/metadata.jsonl ]]; then
    "$X2C" dataset render --random "${X2C_GPU_TEST_FRAMES:-4000}" --seed 2 --out "$TEST" | tail -n 1
fi
args=(--data "$TEST" --split all --json)
[[ -n $TRAIN ]] && args+=(--train-data "$TRAIN")
"$X2C" eval "${args[@]}" --model "$HERE/model.onnx" | tail -n 1 > "$HERE/eval-new.json"
"$X2C" eval "${args[@]}" | tail -n 1 > "$HERE/eval-v8.json"
"$PY" - "$HERE/eval-new.json" "$HERE/eval-v8.json" <<'PYEOF'
import json, sys
new, v8 = (json.load(open(p)) for p in sys.argv[1:3])
def row(name, m):
    print(f"| {name} | {m['mae']:.4f} | [{m['ci95'][0]:.4f}, {m['ci95'][1]:.4f}] |")
print("| method | MAE | 95 % CI |\n|---|---|---|")
row(f"new ({new['model_info']['model_id']})", new["model"])
row(f"v8 ({v8['model_info']['model_id']})", v8["model"])
for k in ("rc", "rt", "mean", "lmkc_oracle", "lmkc_detector"):
    if new["baselines"].get(k):
        row(k.upper().replace("_", " "), new["baselines"][k])
ship = new["model"]["ci95"][1] < v8["model"]["ci95"][0]
print(f"ship: {'yes' if ship else 'no'} (new upper {new['model']['ci95'][1]:.4f} vs v8 lower "
      f"{v8['model']['ci95'][0]:.4f}); 10x below RT would be {new['baselines']['rt']['mae'] / 10:.4f}")
PYEOF
