#!/usr/bin/env bash
# One device call after the lite pack's part 1 (tools/device/README.md, "The 2-part pack"):
#   carry [.device-lite/part2, .device-lite/stage.sh, .device/stage.sh, .device/share, .device/warp-cache.tar.xz]
#   bash tools/device/simt_trip.sh "$OUT"
# 1. bench.simt_probe: each exact-fp32 SIMT variant against the float64 reference, then pairs + ∂Γ/∂q
#    at 1k / 64k / 1M against torch autograd and the tile kernel, and min (JSON lines as they come);
# 2. the kept-warm end-to-end rows of issue #5 (tools/device/latency_trip.sh without graphs and MPPI).
# PROBE_ARGS, PROBE_S (time cap of the probe, s) and LATENCY (0 skips step 2) adjust it.
set -u
out=${1:?output folder}
bash .device-lite/stage.sh >/dev/null || exit 3
source tools/device/env.sh
quiet() { grep -v "^Module\|^Warp\|Devices:\|\"cuda:0\"\|\"cpu\"\|Kernel cache\|/tmp/idf-warp" || true; }
timeout "${PROBE_S:-300}" python3 -m bench.simt_probe --out "$out/simt-probe.jsonl" ${PROBE_ARGS:-} 2>&1 | quiet | tail -60
rc=${PIPESTATUS[0]}
if [[ $rc != 0 && $rc != 124 ]]; then
  # a crash (an illegal address kills the CUDA context and the rest of the probe): each variant's
  # equivalence alone, in its own process, to name the loop that crashes
  echo "simt_probe exited $rc: each variant alone"
  for v in 64:3 64:1 64:3:dense 128:3; do
    timeout 60 python3 -m bench.simt_probe --out "$out/simt-probe-${v//:/-}.jsonl" --variants "$v" --variants-only --pairs 1000 --no-min 2>&1 \
      | quiet | grep -v '"pairs"' | tail -4
    echo "variant $v: rc ${PIPESTATUS[0]}"
  done
fi
if [[ "${LATENCY:-1}" == 1 ]]; then
  GRAPH=0 MPPI=0 TRACE_VARIANTS="${TRACE_VARIANTS:-blocking,warm@2/3}" timeout 240 bash tools/device/latency_trip.sh "$out"
fi
