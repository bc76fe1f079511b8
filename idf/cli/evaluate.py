"""``idf-eval``: accuracy of a weights file on a dataset (the paper's metrics, in cm).

Prints a short table, writes a PNG of the error against the true distance (``--plot``, default
``MODEL.errors.png``; ``--plot none`` to skip) and, as the LAST stdout line, one JSON object:
``rmse_cm``, ``std_cm``, ``mae_cm``, ``acc_5cm``, ``near_rmse_cm``, ... and ``per_link``
(see :mod:`idf.model.evaluate`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="idf-eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, metavar="MODEL.npz", help="weights file (idf-mlp)")
    p.add_argument("--data", nargs="+", required=True, metavar="PATH",
                   help="dataset .npz file(s) with exact distances, concatenated")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda[:N] (default auto)")
    p.add_argument("--batch", type=int, default=65536, help="samples per forward pass")
    p.add_argument("--plot", metavar="PNG", help="error plot path (default MODEL.errors.png; 'none' = no plot)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from idf.errors import IdfError

    try:
        result = run(args)
    except IdfError as exc:
        print(f"idf-eval: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


def run(args: argparse.Namespace) -> dict:
    from idf.model.data import load_dataset
    from idf.model.evaluate import distance_metrics, plot_errors, predict
    from idf.model.weights import load_weights

    if args.plot and args.plot.lower() != "none":  # before evaluating, not after it
        from idf import validate

        validate.output_path(args.plot, "--plot", suffixes=(".png",))
    data = load_dataset(args.data, name="--data")
    model = load_weights(args.model, expect_links=data.links)
    if model.arch.dof != data.dof:
        from idf.errors import ModelFormatError

        raise ModelFormatError(f"{args.model}: model has {model.arch.dof} joints, --data has {data.dof}")
    pred = predict(model, data.q, data.y, device=args.device, batch=args.batch)
    m = distance_metrics(pred, data.d, data.links)
    print(f"{'link':>8} {'rmse_cm':>8} {'std_cm':>8} {'mae_cm':>8} {'acc_5cm':>8} {'n_near':>8}", file=sys.stderr)
    for name, v in [*m["per_link"].items(), ("all", m)]:
        acc = "n/a" if v["acc_5cm"] is None else f"{v['acc_5cm']:.4f}"
        print(f"{name:>8} {v['rmse_cm']:8.4f} {v['std_cm']:8.4f} {v['mae_cm']:8.4f} {acc:>8} {v['n_near']:8d}",
              file=sys.stderr)
    plot = None
    if (args.plot or "").lower() != "none":
        model_path = Path(args.model)
        path = Path(args.plot) if args.plot else model_path.with_name(model_path.stem + ".errors.png")
        plot = str(plot_errors(pred, data.d, data.links, path, f"{model_path.name} ({model.model_id})"))
    return {
        "model": str(args.model),
        "model_id": model.model_id,
        "data": [s.to_json() for s in data.sources],
        "data_sha256": data.sha256,
        "plot": plot,
        **m,
    }


if __name__ == "__main__":
    raise SystemExit(main())
