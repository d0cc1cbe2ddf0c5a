#!/usr/bin/env bash
# Train the KAPLAN U-Net on one CUDA GPU from a cached data directory (core/training/completion.py).
#
#   bash tools/train_kaplan_gpu.sh DATA_DIR [more training options]
#
# DATA_DIR holds the npz shards a CPU run wrote (WORK/data); shards missing from it are generated
# there with one worker per core. The best weights, their card, the checkpoint and the log land in
# $OUT (default out/kaplan_gpu); copy kaplan_unet.pt/.json into core/completion/weights/ to ship
# them after the validation bench. Needs python3 with torch, numpy, scipy and scikit-image; runs
# from a source checkout (the checkout's root is the package hifi3d).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${1:?usage: train_kaplan_gpu.sh DATA_DIR [training options]}"
shift
WORK="${OUT:-$ROOT/out/kaplan_gpu}"
mkdir -p "$WORK"
PKG="$(mktemp -d)"
ln -s "$ROOT" "$PKG/hifi3d"
export PYTHONPATH="$PKG${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device visible to torch')"
set -o pipefail
python3 -m hifi3d.core.training.completion --work "$WORK" --data "$DATA" --device cuda --threads 4 \
    --workers "$(nproc)" --batch 512 --lr 1e-3 --steps 20000 --eval-every 1000 --checkpoint-every 1000 \
    --init "$ROOT/core/completion/weights/kaplan_unet.pt" --max-minutes 8 "$@" 2>&1 | tee "$WORK/train.log"
