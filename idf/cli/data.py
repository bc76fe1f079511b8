"""``idf-data``: generate the balanced IDF dataset, or summarize one.

    idf-data --samples 3000000 --seed 0 --out data/panda-3M.npz [--workers W]
    idf-data --summary data/panda-3M.npz [--plot overview.png]

Generation writes finished chunks to ``<out>.parts/`` and renames the final file into place, so
an interrupted run leaves no corrupt output; rerunning the same command resumes. At the end it
prints the summary (JSON) and saves a PNG overview next to the output (``--no-plot`` to skip).
Every output path (the dataset, its parts folder, the overview) is checked before any work.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from idf import validate
from idf.dataset import (
    DatasetConfig,
    check_parts_folder,
    load_dataset,
    parts_folder,
    plot_dataset,
    summarize_dataset,
    write_dataset,
)
from idf.distances import default_workers
from idf.errors import IdfError


def _human(n: int) -> str:
    for unit, scale in (("M", 1_000_000), ("k", 1_000)):
        if n >= scale and n % scale == 0:
            return f"{n // scale}{unit}"
    return str(n)


def build_parser() -> argparse.ArgumentParser:
    d = DatasetConfig()
    p = argparse.ArgumentParser(
        prog="idf-data",
        description="Generate the balanced dataset of exact robot-point distances (paper, "
        "section III), or summarize one (--summary).",
    )
    dflt = " (default: %(default)s)"
    add = p.add_argument
    add("--samples", type=int, default=d.samples, help="number of samples N" + dflt)
    add("--seed", type=int, default=d.seed, help="base seed; the output depends only on the parameters" + dflt)
    add("--out", type=Path, default=None, help="output .npz (default: data/<robot>-<N>.npz, e.g. data/panda-3M.npz)")
    add("--workers", type=int, default=None, help=f"worker processes (default: all cores, {default_workers()} here)")
    add("--robot", default=d.robot, help="robot name (idf/robots/<name>.toml) or config path" + dflt)
    add("--collided-fraction", type=float, default=d.collided_fraction,
        help="fraction with min_k d_k < threshold" + dflt)
    add("--threshold", type=float, default=d.threshold, help="collision threshold (m)" + dflt)
    add("--box-lower", type=float, nargs=3, default=d.box_lower, metavar=("X", "Y", "Z"),
        help="far-point box lower corner (m, base frame)" + dflt)
    add("--box-upper", type=float, nargs=3, default=d.box_upper, metavar=("X", "Y", "Z"),
        help="far-point box upper corner (m, base frame)" + dflt)
    add("--near-offset", type=float, nargs=2, default=d.near_offset, metavar=("LOW", "HIGH"),
        help="near-point offset along the outward surface normal (m)" + dflt)
    add("--far-surface-fraction", type=float, default=d.far_surface_fraction,
        help="share of the far samples drawn near a link surface (0: box only)" + dflt)
    add("--far-surface-offset", type=float, nargs=2, default=d.far_surface_offset, metavar=("LOW", "HIGH"),
        help="offset of those points along the surface normal (m)" + dflt)
    add("--chunk-size", type=int, default=d.chunk_size, help="samples per chunk (unit of seeding, work, resume)" + dflt)
    add("--fresh", action="store_true", help="discard partial results of an earlier run instead of resuming")
    add("--plot", type=Path, default=None, help="PNG overview path (default: next to the dataset, .png)")
    add("--no-plot", action="store_true", help="do not write the PNG overview")
    add("--quiet", action="store_true", help="no progress bar")
    add("--summary", type=Path, default=None, metavar="PATH", help="summarize a dataset (JSON on stdout) and exit")
    return p


def _check_outputs(out: Path | None, plot: Path | None) -> None:
    """Every path a run writes, checked before its work: the dataset, its parts folder, the plot."""
    if out is not None:
        validate.output_path(out, "--out", suffixes=(".npz",), make_folder=True)
        check_parts_folder(parts_folder(out), "--out")
    if plot is not None:
        validate.output_path(plot, "--plot", suffixes=(".png",), make_folder=True)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.summary is not None:
            _check_outputs(None, None if args.no_plot else args.plot)
            ds = load_dataset(args.summary)
            if args.plot is not None and not args.no_plot:
                plot_dataset(ds, args.plot)
            print(json.dumps(summarize_dataset(ds), indent=2))
            return 0
        config = DatasetConfig(
            samples=args.samples,
            seed=args.seed,
            robot=args.robot,
            collided_fraction=args.collided_fraction,
            threshold=args.threshold,
            box_lower=tuple(args.box_lower),
            box_upper=tuple(args.box_upper),
            near_offset=tuple(args.near_offset),
            far_surface_fraction=args.far_surface_fraction,
            far_surface_offset=tuple(args.far_surface_offset),
            chunk_size=args.chunk_size,
        )
        out = args.out or Path("data") / f"{Path(config.robot).stem}-{_human(config.samples)}.npz"
        plot = None if args.no_plot else args.plot or out.with_suffix(".png")
        _check_outputs(out, plot)
        write_dataset(config, out, workers=args.workers, progress=not args.quiet, resume=not args.fresh)
        ds = load_dataset(out)
        if plot is not None:
            plot = plot_dataset(ds, plot)
            print(f"idf-data: wrote {out} and {plot}", file=sys.stderr)
        else:
            print(f"idf-data: wrote {out}", file=sys.stderr)
        print(json.dumps(summarize_dataset(ds), indent=2))
        return 0
    except IdfError as exc:
        print(f"idf-data: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("idf-data: interrupted; finished chunks are kept, rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
