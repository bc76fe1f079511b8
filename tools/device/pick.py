"""Print the IDF_ENGINE overrides of the fastest profiled variant of one precision.

    python3 tools/device/pick.py kernel-profile.jsonl fp32 [case]    # case: pairs1048576 (default)

Reads bench/kernel_profile.py's JSON lines (ablated variants are skipped) and prints e.g.
"rows_cuda_small=64,rows_cuda_large=64,n_chunk_cuda=256,block_dim_cuda=256,epilogue=layer,k_split_cuda=32",
for a benchmark run of that configuration on the same machine.
"""

from __future__ import annotations

import json
import sys

KEYS = ("rows_cuda_small", "rows_cuda_large", "n_chunk_cuda", "block_dim_cuda", "epilogue", "k_split_cuda", "gemm_cuda")


def main() -> None:
    path, precision = sys.argv[1], sys.argv[2]
    case = sys.argv[3] if len(sys.argv) > 3 else "pairs1048576"
    rows = [json.loads(line) for line in open(path)]
    rows = [r for r in rows if r["precision"] == precision and not r.get("ablate") and f"{case}_us" in r]
    if not rows:
        raise SystemExit(f"no {precision} rows with {case} in {path}")
    best = min(rows, key=lambda r: r[f"{case}_us"])
    print(",".join(f"{k}={best[k]}" for k in KEYS if k in best))
    print(f"{best['variant']}: {best[f'{case}_us']} us", file=sys.stderr)


if __name__ == "__main__":
    main()
