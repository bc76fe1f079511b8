#!/usr/bin/env bash
# The shipped model's recipe, on the GPU machine (tools/device/README.md says how to get there).
#   tools/device/train.sh gen N_TRAIN N_TEST      # datasets (seed 0 train, seed 1 test) in /tmp/idf-data
#   tools/device/train.sh time BATCH              # seconds per training step (to size the epochs)
#   tools/device/train.sh train EPOCHS MINUTES [extra idf-train flags]   # resumes; copies results to $OUT
set -uo pipefail
source tools/device/env.sh
D=/tmp/idf-data T=/tmp/idf-train
mkdir -p $D $T
OUT=${OUT:-/tmp/idf-out}; mkdir -p "$OUT"
case $1 in
  gen)
    python3 -m idf.cli.data --samples "$2" --seed 0 --out $D/train.npz --workers "$(nproc)" --quiet --no-plot | tail -c 1500
    python3 -m idf.cli.data --samples "$3" --seed 1 --out $D/test.npz --workers "$(nproc)" --quiet --no-plot | tail -c 600
    ls -la $D ;;
  time)
    start=$(date +%s)
    python3 -m idf.cli.train --data $D/test.npz --out /tmp/idf-time.npz --epochs 2 --warmup-epochs 0 \
      --batch-size "$2" --max-steps 300 --no-progress --device cuda | tail -c 400
    echo "300 steps + startup: $(( $(date +%s) - start )) s" ;;
  train)
    epochs=$2 minutes=$3; shift 3
    python3 -m idf.cli.train --data $D/train.npz --test-data $D/test.npz --out $T/panda.npz \
      --checkpoint $T/panda.ckpt.pt --resume auto --epochs "$epochs" --max-minutes "$minutes" \
      --no-progress --device cuda "$@" 2>&1 | tail -c 4000
    cp $T/panda.npz $T/panda.loss.png $T/panda.errors.png $T/panda.ckpt.pt "$OUT"/ 2>/dev/null
    ls -la "$OUT" ;;
esac
