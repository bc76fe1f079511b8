#!/usr/bin/env bash
# The request-path latency measurements of issues #5 and #8 in one device call (after staging):
#   source tools/device/env.sh && bash tools/device/latency_trip.sh "$OUT"
# 0. bench.check_gpu.check_graph_replays (graphs with their copies give the bits of plain launches),
#    check_mppi_launch (MPPI's one-launch sampling/eq. (4)/rollout against the torch path on CUDA);
# 1. bench.e2e_trace: hop-by-hop breakdown of the 1 × 1k min+grad query, unpinned and pinned;
# 2. bench.server --e2e-only: the e2e rows, default, pinned (server and client on a core each) and kept warm;
# 3. MPPI frequency (3 trials per arm, one stack): 3 CPUs per stack kept warm (controller GIL switch
#    interval Python's 5 ms and 0.5 ms), pinned only, unpinned.
set -u
out=${1:?output folder}
card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | tr ' ' '-' | tr -d '[:space:]')
echo "card: $card  cpus: $(nproc)  $(lscpu | grep 'Model name' | sed 's/  */ /g')"
quiet() { grep -v "^Module\|^Warp\|Devices:\|\"cuda:0\"\|\"cpu\"\|Kernel cache\|/tmp/idf-warp" || true; }
if [[ "${GRAPH:-1}" == 1 ]]; then
python3 -c "
import sys
from bench.check_gpu import check_graph_replays
from idf.model.weights import load_weights
w = load_weights('services/idf_server/models/panda.npz')
sys.exit(0 if check_graph_replays(w, 'cuda:0', 'auto') else 1)
" 2>&1 | quiet | grep -i "graph"
fi
python3 -c "from bench.check_gpu import check_mppi_launch; check_mppi_launch('cuda:0')" 2>&1 | quiet | grep MPPI
python3 -m bench.server --device cuda --e2e-only --e2e-cpus "${E2E_CPUS:-2/3}" --keep-warm --out "$out/server-e2e.jsonl" 2>&1 | quiet | tail -8
python3 -m bench.e2e_trace --device cuda --queries 400 \
  --variants "${TRACE_VARIANTS:-blocking,blocking@2/2,warm@2/2,blocking@2/3,warm@2/3,spin@2/3}" \
  --out "$out/e2e-trace.json" 2>&1 | quiet | grep "plain p50"
if [[ "${MPPI:-1}" == 1 ]]; then
  for setting in ${MPPI_SETTINGS:-warm3 warm3-gil05 pin3 none}; do
    case $setting in
      warm3) flags="--cpus-per-stack 3 --keep-warm" ;;
      warm3-gil05) flags="--cpus-per-stack 3 --keep-warm --controller-flag=--switch-interval-ms --controller-flag=0.5" ;;
      pin3) flags="--cpus-per-stack 3" ;;
      *) flags="" ;;
    esac
    python3 -m services.controller.experiments mppi --trials 3 --jobs 1 --device cuda $flags \
      --out "$out/exp-mppi-freq-$setting.json" 2>&1 | tail -1 | cut -c1-900
  done
fi
