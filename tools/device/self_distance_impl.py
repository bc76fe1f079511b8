"""Prints the self-distance evaluation the GPU experiment should use: "auto" (the Warp kernel on
CUDA) when ``bench.self_distance``'s result at argv[1] shows it equal to the torch paths and to
the CPU (≤ 1e-5 m), else "gather" (torch's padded gather); "gather" too when the result is
missing or unreadable. See tools/device/README.md."""

import json
import sys

try:
    doc = json.load(open(sys.argv[1]))
    ok = doc["max_abs_diff_to_cpu_m"] <= 1e-5 and doc["max_abs_diff_between_methods_m"] <= 1e-5
except (IndexError, OSError, ValueError, KeyError, TypeError):
    ok = False
print("auto" if ok else "gather")
