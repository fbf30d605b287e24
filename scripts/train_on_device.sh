#!/usr/bin/env bash
# Train the built-in model's recipe at a higher resolution and batch on one GPU (an H100: about
# 9 minutes in all), then export the model, its samples and a JSON of figures to $OUT.
#
#   OUT=/path/to/out bash scripts/train_on_device.sh
#
# Environment (defaults for one H100; TINY=1 runs a seconds-long CPU smoke test of the same path):
#   OUT            output folder (required): model/, samples.png, figures.json, train.log
#   SIZE=128x160   training resolution (H:W = 0.8, like RUGD)      N_TRAIN=10000 world ID scenes
#   CHANNELS=64,128,256,256  ATTENTION=0,0,0,1   BATCH=64   STEPS=6000   MINUTES=7   LR=2e-4
#   DEVICE=cuda    WORKERS=$(nproc)
# A model trained this way ships only after the CPU quality checks pass (experiments/edit_quality.py,
# experiments/model_quality.py on a world seed the model never saw; see the model card).
set -euo pipefail
: "${OUT:?set OUT to the output folder}"
cd "$(dirname "$0")/.."
if [[ "${TINY:-0}" == "1" ]]; then
  SIZE=${SIZE:-16x20} N_TRAIN=${N_TRAIN:-8} CHANNELS=${CHANNELS:-16,32} ATTENTION=${ATTENTION:-0,1}
  BATCH=${BATCH:-2} STEPS=${STEPS:-2} MINUTES=${MINUTES:-1} DEVICE=${DEVICE:-cpu} WORKERS=${WORKERS:-1}
  SAMPLES=${SAMPLES:-4}
fi
SIZE=${SIZE:-128x160} N_TRAIN=${N_TRAIN:-10000} CHANNELS=${CHANNELS:-64,128,256,256}
ATTENTION=${ATTENTION:-0,0,0,1} BATCH=${BATCH:-64} STEPS=${STEPS:-6000} MINUTES=${MINUTES:-7}
LR=${LR:-2e-4} DEVICE=${DEVICE:-cuda} WORKERS=${WORKERS:-$(nproc)} SAMPLES=${SAMPLES:-64}
mkdir -p "$OUT"
DATA="$OUT/world"
started=$(date +%s)
python -m anomsynth world "$DATA" --n-train "$N_TRAIN" --n-test 4 --n-val 4 --size "$SIZE" --seed 0 --workers "$WORKERS"
world_done=$(date +%s)
python -m anomsynth train "$DATA" -o "$OUT/run" --size "$SIZE" --channels "$CHANNELS" --attention "$ATTENTION" \
  --batch-size "$BATCH" --steps "$STEPS" --lr "$LR" --lr-schedule cosine --loss-weighting min-snr \
  --warmup-steps 200 --save-every 1000 --max-minutes "$MINUTES" --device "$DEVICE" 2>&1 | tee "$OUT/train.log" | tail -n 40
train_done=$(date +%s)
rm -rf "$OUT/model" && cp -r "$OUT/run/model" "$OUT/model"
python - "$OUT" "$SAMPLES" "$started" "$world_done" "$train_done" <<'PY'
import json, sys, time
from pathlib import Path
from torchvision.utils import save_image
from anomsynth.diffusion.loaders import load_model
from anomsynth.diffusion.sampler import sample_unguided
out, n, started, world_done, train_done = Path(sys.argv[1]), int(sys.argv[2]), *map(float, sys.argv[3:])
model = load_model(out / "model")
t0 = time.time()
samples = sample_unguided(model, n, steps=50, seed=1000)
save_image(samples, str(out / "samples.png"), nrow=8, padding=2, pad_value=1.0)
meta = json.loads((out / "model" / "model.json").read_text())["training"]
figures = {"world_seconds": world_done - started, "train_seconds": train_done - world_done,
           "sample_seconds_per_image": (time.time() - t0) / n, "steps": meta.get("step"), "loss": meta.get("loss"),
           "image_size": list(model.image_size), "parameters": sum(p.numel() for p in model.parameters())}
(out / "figures.json").write_text(json.dumps(figures, indent=1))
print(json.dumps(figures))
PY
rm -rf "$DATA" "$OUT/run/checkpoint.safetensors"
