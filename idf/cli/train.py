"""``idf-train``: train the IDF MLP on dataset files, export the weights file with its metrics.

Writes, next to ``--out MODEL.npz``: ``MODEL.ckpt.pt`` (resumable checkpoint, see ``--resume``),
``MODEL.loss.png`` (loss curves) and ``MODEL.errors.png`` (error against true distance on the test
set, or the validation split). The last stdout line is a JSON summary.

Long trainings on machines with a per-call time limit::

    idf-train --data D.npz --out M.npz --epochs 400 --max-minutes 9 --resume auto   # call 1
    idf-train --data D.npz --out M.npz --epochs 400 --max-minutes 9 --resume auto   # call 2, ...

Each call stops cleanly before its budget, writes the checkpoint and exports the best model so far;
the next call continues exactly where it stopped (model, optimizer, schedule, epoch, batch order).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

S = argparse.SUPPRESS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="idf-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    io = p.add_argument_group("data and outputs")
    io.add_argument("--data", nargs="+", required=True, metavar="PATH",
                    help="dataset .npz file(s) (q, y, d, links, params), concatenated in order")
    io.add_argument("--out", required=True, metavar="MODEL.npz", help="weights file to write")
    io.add_argument("--test-data", nargs="+", metavar="PATH",
                    help="held-out dataset file(s) to evaluate the exported model on (metrics in metadata)")
    io.add_argument("--checkpoint", metavar="CKPT", help="checkpoint path (default: MODEL.ckpt.pt next to --out)")
    io.add_argument("--resume", metavar="CKPT",
                    help="continue from this checkpoint; 'auto' = the --checkpoint path if it exists, else start fresh")

    m = p.add_argument_group("model")
    m.add_argument("--hidden", type=int, nargs="+", default=S, help="hidden widths (default 256 ×5)")
    m.add_argument("--skip-layer", type=int, default=S, help="hidden layer that re-takes the input (default 3)")
    m.add_argument("--robot", default=S, help="robot description the data is for (default panda)")

    o = p.add_argument_group("optimization (kept from the checkpoint when resuming)")
    o.add_argument("--epochs", type=int, default=S, help="epochs (default 200)")
    o.add_argument("--batch-size", type=int, default=S, help="samples per step (default 4096)")
    o.add_argument("--lr", type=float, default=S, help="peak learning rate (default 1e-3)")
    o.add_argument("--weight-decay", type=float, default=S, help="AdamW weight decay (default 0)")
    o.add_argument("--schedule", choices=("cosine", "onecycle", "plateau", "constant"), default=S,
                   help="lr schedule (default cosine with linear warmup)")
    o.add_argument("--warmup-epochs", type=float, default=S, help="warmup length, epochs (default 2)")
    o.add_argument("--min-lr-ratio", type=float, default=S, help="final lr / lr for cosine, onecycle (default 0.01)")
    o.add_argument("--plateau-factor", type=float, default=S, help="lr factor on plateau (default 0.5)")
    o.add_argument("--plateau-patience", type=int, default=S, help="plateau patience, epochs (default 5)")
    o.add_argument("--grad-clip", type=float, default=S, help="max gradient norm, 0 = off (default 0)")
    o.add_argument("--loss", choices=("mse", "huber"), default=S, help="loss on errors in cm (default mse)")
    o.add_argument("--huber-delta-cm", type=float, default=S, help="Huber delta, cm (default 1)")
    o.add_argument("--near-weight", type=float, default=S,
                   help="extra weight of entries with true distance < --near-m (default 1: they count double)")
    o.add_argument("--near-m", type=float, default=S, help="near-surface threshold, m (default 0.05)")
    o.add_argument("--no-normalize", dest="normalize_inputs", action="store_false", default=S,
                   help="do not standardize the input features")
    o.add_argument("--no-normalize-outputs", dest="normalize_outputs", action="store_false", default=S,
                   help="MLP outputs in --output-unit-m instead of per-link standardized distances")
    o.add_argument("--output-unit-m", type=float, default=S, help="MLP output unit with --no-normalize-outputs (0.01)")
    o.add_argument("--val-fraction", type=float, default=S, help="validation share (default 0.05)")
    o.add_argument("--seed", type=int, default=S, help="seed of init, split and batch order (default 0)")
    o.add_argument("--patience", type=int, default=S, help="early stopping patience, epochs, 0 = off (default 30)")
    o.add_argument("--min-delta", type=float, default=S, help="improvement that resets patience, cm² (default 0)")

    r = p.add_argument_group("this run")
    r.add_argument("--device", default="auto", help="auto | cpu | cuda[:N] (default auto)")
    r.add_argument("--max-minutes", type=float, help="stop cleanly (checkpoint + export) within this many minutes")
    r.add_argument("--max-steps", type=int, help="stop after this many optimizer steps in this call")
    r.add_argument("--reserve-seconds", type=float, default=30.0,
                   help="of --max-minutes, seconds kept for the final evaluation, export and plots (default 30)")
    r.add_argument("--eval-batch", type=int, default=65536, help="samples per evaluation pass")
    r.add_argument("--log-every", type=int, default=10, help="a log line every N epochs")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    r.add_argument("--no-plot", action="store_true", help="skip the PNGs (e.g. on intermediate resumed calls)")
    return p


CONFIG_KEYS = (
    "hidden", "skip_layer", "robot", "epochs", "batch_size", "lr", "weight_decay", "schedule", "warmup_epochs",
    "min_lr_ratio", "plateau_factor", "plateau_patience", "grad_clip", "loss", "huber_delta_cm", "near_weight",
    "near_m", "normalize_inputs", "normalize_outputs", "output_unit_m", "val_fraction", "seed", "patience", "min_delta",
)


def _robot_name(spec: object) -> object:
    """The robot name behind a dataset's ``robot`` parameter (a name, or a .toml config path)."""
    from idf.errors import ConfigError
    from idf.robot import RobotConfig

    if isinstance(spec, str) and spec.endswith(".toml"):
        try:
            return RobotConfig.named(spec).name
        except ConfigError:
            return spec
    return spec


def main(argv: list[str] | None = None) -> int:
    started = time.monotonic()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    try:
        summary = run(args, argv, started)
    except Exception as exc:
        from idf.errors import IdfError

        if not isinstance(exc, IdfError):
            raise
        print(f"idf-train: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


def run(args: argparse.Namespace, argv: list[str], started: float) -> dict:
    from idf import validate
    from idf.errors import ConfigError
    from idf.model.data import load_dataset
    from idf.model.evaluate import distance_metrics, plot_errors, predict
    from idf.model.train import RunLimits, TrainConfig, export_weights, fit, load_checkpoint, plot_history
    from idf.model.weights import save_weights
    from idf.robot import load_robot

    out = Path(args.out)
    validate.output_path(out, "--out")  # before training, not after it
    ckpt_path = Path(args.checkpoint) if args.checkpoint else out.with_name(out.stem + ".ckpt.pt")
    validate.output_path(ckpt_path, "--checkpoint")
    given = {k: getattr(args, k) for k in CONFIG_KEYS if hasattr(args, k)}
    resume = None
    if args.resume == "auto":
        resume = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    elif args.resume:
        resume = load_checkpoint(args.resume)
    if resume is not None:
        config = TrainConfig.from_json(dict(resume["config"]))
        clash = {k: v for k, v in given.items() if (tuple(v) if k == "hidden" else v) != getattr(config, k)}
        if clash:
            raise ConfigError(
                f"--resume: these options differ from the checkpoint's config and cannot change mid-training: "
                f"{ {k: (getattr(config, k), v) for k, v in clash.items()} } (checkpoint, given)"
            )
    else:
        config = TrainConfig(**given)
    limits = RunLimits(device=args.device, max_minutes=args.max_minutes, max_steps=args.max_steps,
                       reserve_s=args.reserve_seconds, started_at=started, progress=not args.no_progress,
                       log_every=args.log_every, eval_batch=args.eval_batch)

    robot = load_robot(config.robot, shared=True)
    data = load_dataset(args.data, expect_links=robot.link_names, expect_dof=robot.dof, name="--data",
                        limits=(robot.lower, robot.upper))  # the robot trained, whatever the files say
    for src in data.sources:
        made_for = src.params.get("robot")
        if made_for is not None and _robot_name(made_for) != robot.name:
            raise ConfigError(f"--data: {src.path} was made for robot {made_for!r}, training {robot.name!r}")
    test = None
    if args.test_data:
        test = load_dataset(args.test_data, expect_links=robot.link_names, expect_dof=robot.dof, name="--test-data",
                            limits=(robot.lower, robot.upper))
        train_parts = {s.sha256: s.path for s in data.sources}
        for s in test.sources:
            if s.sha256 in train_parts:
                raise ConfigError(f"--test-data: {s.path} holds the same samples as --data {train_parts[s.sha256]}; "
                                  f"the test set must not be trained on")

    command = shlex.join(["idf-train", *argv])
    result = fit(config, data, limits, checkpoint=ckpt_path, resume=resume, command=command)

    # metrics of the exported (folded, raw-unit) weights, as the server will see them
    folded = result.model.to_weights()
    vi = result.val_index
    val_pred = predict(folded, data.q[vi], data.y[vi], device=args.device, batch=args.eval_batch)
    metrics = {"validation": distance_metrics(val_pred, data.d[vi], data.links)}
    shown = ("validation", val_pred, data.d[vi])
    if test is not None:
        test_pred = predict(folded, test.q, test.y, device=args.device, batch=args.eval_batch)
        metrics["test"] = distance_metrics(test_pred, test.d, test.links)
        metrics["test"]["data"] = [s.to_json() for s in test.sources]
        shown = ("test", test_pred, test.d)
    head = metrics[shown[0]]
    metrics.update(split=shown[0], **{k: head[k] for k in ("rmse_cm", "std_cm", "mae_cm", "acc_5cm", "near_rmse_cm")})
    norm = {"feat_mean": result.model.feat_mean.tolist(), "feat_std": result.model.feat_std.tolist(),
            "out_offset_m": result.model.out_offset.tolist(), "out_unit_m": result.model.out_unit.tolist()}
    weights = export_weights(result, data, robot, metrics, extra={"normalization": norm, "complete": result.finished})
    save_weights(out, weights)
    plots = []
    if not args.no_plot:
        title = f"{out.name} ({weights.model_id})"
        plots.append(str(plot_history(result.history, out.with_name(out.stem + ".loss.png"), title)))
        plots.append(str(plot_errors(shown[1], shown[2], data.links, out.with_name(out.stem + ".errors.png"),
                                     f"{title} on {shown[0]}")))
    return {
        "status": result.status,
        "finished": result.finished,
        "out": str(out),
        "model_id": weights.model_id,
        "checkpoint": str(ckpt_path),
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "global_step": result.global_step,
        "elapsed_s": round(result.elapsed_s, 1),
        "device": result.device,
        "plots": plots,
        "metrics": {k: metrics[k] for k in ("split", "rmse_cm", "std_cm", "mae_cm", "acc_5cm", "near_rmse_cm")},
    }


if __name__ == "__main__":
    raise SystemExit(main())
