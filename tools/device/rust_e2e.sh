#!/usr/bin/env bash
# The issue #5 end-to-end row with the Rust client (clients/rust, idf-query) on a GPU host, after
# the 3-part pack is staged (tools/device/README.md). Build here first:
#   (cd clients/rust && cargo build --release --locked)
#   carry [clients/rust/target/release/idf-query, .device/stage.sh, .device/share, .device/warp-cache.tar.xz]
#   bash tools/device/rust_e2e.sh "$OUT"
# The server (fp16x3, the CUDA default) pinned to CPU 2 and kept warm; the client on CPU 3, first
# plain, then with an idle-priority spinner keeping CPU 3 awake, then unpinned. Rows → $OUT/rust-e2e.jsonl.
set -u
out=${1:?output folder}
source tools/device/env.sh
export IDF_ZENOH_RENDEZVOUS=tcp/127.0.0.1:17452
bin=clients/rust/target/release/idf-query
python3 - "$out" <<'PY'
import json, sys
import numpy as np
r = np.random.default_rng(0)
q = [[0.1, -0.6, 0.2, -2.2, 0.1, 1.7, 0.8]]
for n, name, grad in [(1000, "q1k", True), (1, "q1", False)]:
    json.dump(dict(mode="min", q=q, points=r.uniform(-0.8, 0.8, (n, 3)).tolist(), gradients=grad),
              open(f"{sys.argv[1]}/{name}.json", "w"))
PY
python3 -m services.idf_server --device cuda --cpus 2 --keep-warm --log-level WARNING > "$out/server.log" 2>&1 &
server=$!
sleep 12
for mode in pinned warm; do
  spin=""
  if [[ $mode == warm ]]; then taskset -c 3 chrt -i 0 sh -c 'while :; do :; done' & spin=$!; fi
  for input in q1k q1; do
    taskset -c 3 $bin --input "$out/$input.json" --repeat 2000 --warmup 200 --timeout 2 | tee -a "$out/rust-e2e.jsonl"
  done
  [[ -n $spin ]] && kill $spin
done
$bin --input "$out/q1k.json" --repeat 2000 --warmup 200 | tee -a "$out/rust-e2e.jsonl"
kill $server; wait $server; tail -1 "$out/server.log"
