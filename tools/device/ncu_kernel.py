"""One fused-kernel launch to put under Nsight Compute (the GPU machine has ncu):

    ncu -k regex:idf_mlp_fp32_t7 --launch-skip 4 --launch-count 1 --section SpeedOfLight \
        --section Occupancy --section WarpStateStats --section LaunchStats \
        python3 tools/device/ncu_kernel.py --precision fp32 --pairs 65536

Runs ``--repeat`` pairs + ∂Γ/∂q calls of the shipped model in one precision and engine config
(``IDF_ENGINE`` overrides apply), so ncu can skip the warm-up launches and profile a steady one.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--precision", default="fp32")
    p.add_argument("--pairs", type=int, default=65_536)
    p.add_argument("--repeat", type=int, default=6)
    p.add_argument("--device", default="cuda")
    a = p.parse_args()
    import sys

    sys.path.insert(0, str(ROOT))
    from idf.model.weights import load_weights
    from services.idf_server.engine import EngineConfig, IdfEngine

    weights = load_weights(ROOT / "services/idf_server/models/panda.npz")
    eng = IdfEngine(weights, a.device, a.precision, EngineConfig.from_env())
    rng = np.random.default_rng(0)
    q = rng.uniform(-2.6, 2.6, (a.pairs, weights.arch.dof)).astype(np.float32)
    y = rng.uniform(-1, 1, (a.pairs, 3)).astype(np.float32)
    for _ in range(a.repeat):
        eng.pairs(q, y, gradients=True)
    print(f"ran {a.repeat} × pairs+grad {a.pairs} in {a.precision}")


if __name__ == "__main__":
    main()
