"""Compile the server's CUDA kernels ahead of time, here (no GPU needed: Warp's NVRTC), for the GPU machine.

Warp builds a CUDA module on its first launch, and the fused kernels (cuBLASDx LTOs) take 10 s to
minutes each there, paid out of the device budget. This compiles every variant the engine uses
(all precisions, the default EngineConfig) plus the profiling variants of bench/kernel_profile.py
for one architecture as CUBIN (Warp would pick PTX when the driver is at least as new as its CUDA
toolkit; tools/device/env.sh sets IDF_WARP_CUDA_OUTPUT=cubin, which the engine passes to
``warp.config.cuda_output``), into a fresh Warp kernel cache, and packs it as a .tar.xz
(~0.2 MB per variant). On the GPU machine, tools/device/env.sh unpacks it into WARP_CACHE_PATH,
where Warp finds the modules by their hash (same Warp version, same sources). ``--ptx`` adds PTX.

    python tools/device/aot.py                         # sm_90 (H100, H200) → .device/warp-cache.tar.xz
    python tools/device/aot.py --no-profile --arch 90
    python tools/device/aot.py --variants fp32-chunk-r64-n32 --engine epilogue=layer,n_chunk_cuda=256,k_split_cuda=32
    python tools/device/aot.py --only idf_simt,idf_mma --merge .device/warp-cache.tar.xz   # rebuild what changed
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--arch", type=int, default=90)
    p.add_argument("--out", type=Path, default=ROOT / ".device/warp-cache.tar.xz")
    p.add_argument("--no-profile", action="store_true", help="only the engine's default variants")
    p.add_argument("--variants", default=None, help="comma list: only these bench/kernel_profile.py variants")
    p.add_argument("--engine", action="append", default=[], metavar="OVERRIDES",
                   help="also the kernels of EngineConfig.parse(OVERRIDES) in every precision (repeatable)")
    p.add_argument("--precisions", default="fp32,tf32,fp16,bf16,fp16x2,fp16x3")
    p.add_argument("--ptx", action="store_true", help="also PTX (for drivers ≥ the toolkit without the env)")
    p.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 4))
    p.add_argument("--only", default=None, help="comma list of module-name prefixes: build only those")
    p.add_argument("--merge", type=Path, default=None,
                   help="start from this cache tarball (its modules of the --only prefixes are dropped)")
    a = p.parse_args()

    cache = Path(tempfile.mkdtemp(prefix="idf-aot-"))
    only = tuple(f"wp_{x}" for x in a.only.split(",")) if a.only else None
    if a.merge:
        with tarfile.open(a.merge) as tar:
            tar.extractall(cache, filter="data")
        for d in (cache.glob("*/wp_*") if only else ()):
            if d.name.startswith(only):
                for f in d.iterdir():
                    f.unlink()
                d.rmdir()
    os.environ["WARP_CACHE_PATH"] = str(cache)
    sys.path.insert(0, str(ROOT))
    import warp as wp

    wp.config.quiet = True
    wp.init()
    from idf.model.weights import load_weights
    from services.idf_server.selection import EngineConfig, engine_kernels
    from services.idf_server.kernels import mlp as mlp_module
    from services.idf_server.kernels import reduce as reduce_module
    import idf.control.rollout_warp  # noqa: F401 - registers MPPI's kernel module
    import idf.control.self_distance_warp  # noqa: F401 - and its self-collision kernel's

    weights = load_weights(ROOT / "services/idf_server/models/panda.npz")
    kernels = []
    configs = [EngineConfig()] + [EngineConfig.parse(o) for o in a.engine]
    for prec in a.precisions.split(","):
        for cfg in configs:
            kernels += engine_kernels(weights, prec, cfg, cuda=True)
    from services.idf_server.kernels.simt import simt_kernel, simt_layout_for

    for rows in (16, 32, 64, 128):  # the simt kernel's layouts (engine defaults and bench/simt_probe.py)
        for prefetch in (1, 3):
            for sparse in (True, False):
                lay = simt_layout_for(weights, True, rows, prefetch, sparse)
                kernels += [simt_kernel(lay, t) for t in (0, lay.dof) if lay.holds(t)]
    if not a.no_profile:
        from bench.kernel_profile import variant_kernels

        kernels += variant_kernels(weights, a.variants.split(",") if a.variants else None)
    modules = {id(k.module): k.module for k in kernels}
    modules[id(mlp_module)] = mlp_module.__name__  # min_finish
    modules[id(reduce_module)] = reduce_module.__name__  # dense_min
    modules["mppi"] = "idf.control.rollout_warp"  # MPPI's one-launch sampling/eq. (4)/rollout
    modules["self"] = "idf.control.self_distance_warp"  # MPPI's self-collision bound (both levels)
    if only:
        name = lambda m: "wp_" + (m if isinstance(m, str) else m.name)  # noqa: E731
        modules = {k: m for k, m in modules.items() if name(m).startswith(only)}
    print(f"compiling {len(modules)} modules for sm_{a.arch} with {a.workers} workers into {cache}")

    def build(mod):
        t0 = time.perf_counter()
        for ptx in (False, True) if a.ptx else (False,):
            wp.compile_aot_module(mod, arch=a.arch, use_ptx=ptx)
        name = mod if isinstance(mod, str) else mod.name
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", flush=True)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(a.workers) as ex:
        list(ex.map(build, modules.values()))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    keep = lambda ti: None if ti.name.endswith(".cu") or "/lto" in ti.name else ti  # noqa: E731 - binaries only
    with tarfile.open(a.out, "w:xz") as tar:
        tar.add(cache / wp.config.version, arcname=wp.config.version, filter=keep)
    print(f"done in {time.perf_counter() - t0:.0f} s: {a.out} ({a.out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
