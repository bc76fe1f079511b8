"""Print the IDF_ENGINE overrides of the fastest profiled variant of one precision.

    python3 tools/device/pick.py kernel-profile.jsonl fp32 [case]    # case: pairs1048576 (default)

Reads bench/kernel_profile.py's JSON lines (ablated variants are skipped) and prints e.g.
"rows_cuda_small=64,rows_cuda_large=64,n_chunk_cuda=256,block_dim_cuda=256,epilogue=layer,k_split_cuda=32",
for a benchmark run of that configuration on the same machine.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))



def main() -> None:
    if any(a in ("-h", "--help") for a in sys.argv[1:]):
        print(__doc__)
        return
    if len(sys.argv) < 3:
        raise SystemExit("usage: python3 tools/device/pick.py KERNEL_PROFILE.jsonl PRECISION [CASE]  (--help)")
    path, precision = sys.argv[1], sys.argv[2]
    case = sys.argv[3] if len(sys.argv) > 3 else "pairs1048576"
    rows = [json.loads(line) for line in open(path)]
    rows = [r for r in rows if r["precision"] == precision and not r.get("ablate") and f"{case}_us" in r]
    if not rows:
        raise SystemExit(f"no {precision} rows with {case} in {path}")
    best = min(rows, key=lambda r: r[f"{case}_us"])
    from services.idf_server.engine import EngineConfig  # the variant's fields are EngineConfig's

    keys = [f.name for f in dataclasses.fields(EngineConfig) if f.name in best and f.name != "ablate"]
    print(",".join(f"{k}={best[k]}" for k in keys))
    print(f"{best['variant']}: {best[f'{case}_us']} us", file=sys.stderr)


if __name__ == "__main__":
    main()
