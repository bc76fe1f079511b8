"""Where a benchmark writes: its ``--out`` checked before the run, the JSON (+ PNG) written after."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable


def checked_out(ap: argparse.ArgumentParser, out: Path) -> Path:
    """``out`` if a ``.json`` file can be written there (its folder made later); a usage error
    (exit 2) otherwise — before any work, so a long run's result is not lost to a bad path."""
    from idf.errors import ConfigError
    from idf.validate import output_path

    try:
        output_path(out, "--out", (".json",), make_folder=True)
    except ConfigError as exc:
        ap.error(str(exc))
    return out


def write_result(out: Path, doc: dict, plot: Callable[[dict, Path], None] | None = None) -> None:
    """``doc`` as indented JSON at ``out`` and, with ``plot``, its figure beside it (``.png``);
    says where."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    if plot is None:
        print(f"wrote {out}")
        return
    plot(doc, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")
