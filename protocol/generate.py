"""Regenerate protocol/idf_pb2.py (+ .pyi) from protocol/idf.proto with grpcio-tools' protoc.

``python -m protocol.generate`` (``make proto``) rewrites the committed files;
``python -m protocol.generate --check`` exits 1 if they differ from a fresh generation.
The output depends only on idf.proto and the pinned grpcio-tools version.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from idf.errors import IdfError

HERE = Path(__file__).resolve().parent
PROTO = "idf.proto"
OUTPUTS = ("idf_pb2.py", "idf_pb2.pyi")


def generate(out_dir: Path) -> list[Path]:
    """Run protoc on protocol/idf.proto, writing idf_pb2.py and idf_pb2.pyi into ``out_dir``."""
    from grpc_tools import protoc  # dev dependency: only needed to regenerate

    out_dir.mkdir(parents=True, exist_ok=True)
    rc = protoc.main(["protoc", f"-I{HERE}", f"--python_out={out_dir}", f"--pyi_out={out_dir}", PROTO])
    if rc != 0:
        raise IdfError(f"protoc failed on {HERE / PROTO} with exit status {rc}")
    return [out_dir / name for name in OUTPUTS]


def stale_outputs() -> list[str]:
    """Names of committed generated files that differ from a fresh generation (empty = up to date)."""
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp))
        return [
            p.name
            for p in fresh
            if not (HERE / p.name).is_file() or (HERE / p.name).read_bytes() != p.read_bytes()
        ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare, exit 1 when stale")
    args = parser.parse_args(argv)
    if args.check:
        stale = stale_outputs()
        if stale:
            print(f"stale generated files: {', '.join(stale)}; run `make proto`", file=sys.stderr)
            return 1
        print("generated files are up to date")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        for p in generate(Path(tmp)):
            shutil.copyfile(p, HERE / p.name)
            print(f"wrote {HERE / p.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
