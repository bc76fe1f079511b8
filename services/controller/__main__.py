"""``idf-controller``: the controller services. ``idf-controller qp-ik --help``, ``idf-controller mppi --help``.

Each controller lives in its own module, imported only when chosen (MPPI pulls in torch/warp
setup the QP-IK controller does not need). A controller module provides
``add_arguments(parser)`` (its own flags) and ``run(args) -> int``; the shared Zenoh flags
(``--mode``, ``--connect``, ``--listen``, ``--config``, …) are added here, the same for all.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from idf.alloc import tune_allocator
from idf.cpus import add_cpu_args, apply_cpu_args
from idf.errors import IdfError

CONTROLLERS = {
    "qp-ik": ("services.controller.qp_ik", "reactive QP inverse kinematics with IDF constraints (paper eq. 2)"),
    "mppi": ("services.controller.mppi", "sampling-based MPC with the IDF-gradient heuristic (paper eq. 3-4)"),
}


def _usage() -> str:
    lines = ["usage: idf-controller {" + ",".join(CONTROLLERS) + "} [options]", "", "controllers:"]
    lines += [f"  {name:8s} {desc}" for name, (_, desc) in CONTROLLERS.items()]
    lines += ["", "idf-controller NAME --help lists a controller's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    tune_allocator()  # megabyte messages without page-fault storms (idf/alloc.py)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name = argv[0]
    if name not in CONTROLLERS:
        print(f"idf-controller: unknown controller {name!r}; expected one of {list(CONTROLLERS)}\n\n{_usage()}",
              file=sys.stderr)
        return 2
    module_name, desc = CONTROLLERS[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        print(f"idf-controller {name}: cannot import {module_name} ({exc})", file=sys.stderr)
        return 2
    from protocol.zenoh_config import add_zenoh_args

    parser = argparse.ArgumentParser(prog=f"idf-controller {name}", description=desc)
    module.add_arguments(parser)
    add_cpu_args(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv[1:])
    try:
        apply_cpu_args(args)
        return int(module.run(args) or 0)
    except IdfError as exc:
        print(f"idf-controller {name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
