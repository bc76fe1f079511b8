"""The experiment harness's trial checkpoint: ``<out>.trials.jsonl`` next to the results.

:mod:`services.controller.experiments` appends every finished trial and every controller's
final report to it as it goes, so that a run stopped by ``--time-budget``, a kill or an
interrupt can be continued with ``--resume``. It is removed once a complete run has written
its outputs.

File format (JSON Lines, one object per line, each line ended by a newline)::

    {"type": "header", "identity": {...}}                      line 1: the run's identity
    {"type": "trial", "arm": "with_idf", "trial": {...}}       a finished trial (EpisodeResult.to_dict())
    {"type": "report", "arm": "with_idf", "report": {...}}     a controller's final report

``identity`` is :meth:`ExperimentConfig.identity` (kind, seed, scenario, model, device, control
period, hold, sim-time bound, every arm's controller flags): the settings a trial's outcome
depends on. ``--trials``, ``--jobs`` and the time budget are not part of it, so a run may be
resumed with more trials or another number of stacks. Trial records may carry keys that
:class:`~services.orchestrate.EpisodeResult` does not have (``success``, derived); they are
ignored on reading.

What ``--resume`` accepts and refuses:

* no file: nothing to resume; the run starts from scratch (a fresh header is written);
* a header whose identity equals this run's, then trial/report records: those trials are
  skipped, the reports kept for the merged controller report;
* a last line cut short by a killed run (not JSON and not ended by a newline, after the
  header): dropped with a warning and the file rewritten without it, so that trial runs again;
* anything else is refused with a :class:`~idf.errors.ConfigError` and the file left as it was:
  an unreadable file, a line that is not JSON elsewhere, no header line or a header without an
  identity, an identity other than this run's, a record of unknown type or missing fields.

Without ``--resume`` an existing file is overwritten by a fresh header. This module knows
nothing of :class:`ExperimentConfig`: it is given the file's path and the identity.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
from pathlib import Path
from typing import Callable

from idf.errors import ConfigError
from services.orchestrate import EpisodeResult


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def trial_record(arm: str, trial: EpisodeResult) -> dict:
    """The checkpoint line of ``trial`` of ``arm``."""
    return {"type": "trial", "arm": arm, "trial": trial.to_dict()}


def trial_from_record(trial: dict) -> EpisodeResult:
    """The :class:`EpisodeResult` of a trial record's ``"trial"`` object (unknown keys ignored)."""
    names = {f.name for f in dataclasses.fields(EpisodeResult)}
    return EpisodeResult(**{k: v for k, v in trial.items() if k in names})


class Checkpoint:
    """Finished trials and controller reports, one JSON line each, next to the results.

    ``path``: the file; ``identity``: the run's settings (JSON-serialisable dict), written into
    the header and, with ``resume``, compared with the header of an existing file (see the
    module docstring for what is accepted). ``warn`` receives the warning about a dropped
    truncated last line. ``add_trial``/``add_report`` are thread-safe (the stacks of a
    ``--jobs`` run add trials from their threads).
    """

    def __init__(self, path: str | Path, identity: dict, *, resume: bool = False,
                 warn: Callable[[str], None] = _stderr):
        self.path, self.identity = Path(path), identity
        self._warn = warn
        self._lock = threading.Lock()  # the stacks of a --jobs run add trials from their threads
        self.trials: dict[str, list[EpisodeResult]] = {}
        self.reports: dict[str, list[dict]] = {}
        if resume and self.path.exists():
            self._load()
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._write({"type": "header", "identity": self.identity}, mode="w")

    def _load(self) -> None:
        """Read a checkpoint for ``--resume``. A truncated last line (a run killed mid-write) is
        dropped with a warning, and the file rewritten without it (its trial runs again); any
        other damage is a :class:`ConfigError`."""
        try:
            text = self.path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"resume: cannot read checkpoint {self.path}: {exc}") from exc
        raw = [ln for ln in text.splitlines() if ln.strip()]
        unterminated = bool(text) and not text.endswith("\n")  # a write cut short: no newline yet
        rewrite = unterminated  # so that the next append starts a line of its own
        lines: list = []
        for i, ln in enumerate(raw):
            try:
                lines.append(json.loads(ln))
            except ValueError as exc:
                if i == len(raw) - 1 and i > 0 and unterminated:
                    self._warn(f"warning: resume: {self.path}: ignoring its truncated last line ({exc}); "
                               "that trial runs again")
                    raw = raw[:-1]
                    break
                raise ConfigError(f"resume: {self.path} line {i + 1} is not JSON ({exc}); "
                                  "delete the file or drop --resume") from exc
        head = lines[0] if lines else None
        if not isinstance(head, dict) or head.get("type") != "header":
            raise ConfigError(f"resume: {self.path} is not a harness checkpoint (no header line)")
        if not isinstance(head.get("identity"), dict):
            raise ConfigError(f"resume: {self.path} is not a harness checkpoint (its header has no identity)")
        if head["identity"] != self.identity:
            raise ConfigError(f"resume: {self.path} was made with {head['identity']}, "
                              f"this run has {self.identity}; use the same settings or drop --resume")
        for i, rec in enumerate(lines[1:], start=2):
            try:
                if rec["type"] == "trial":
                    self.trials.setdefault(str(rec["arm"]), []).append(trial_from_record(rec["trial"]))
                elif rec["type"] == "report":
                    if not isinstance(rec["report"], dict):
                        raise TypeError("report is not an object")
                    self.reports.setdefault(str(rec["arm"]), []).append(rec["report"])
                else:
                    raise ValueError(f"unknown record type {rec['type']!r}")
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                raise ConfigError(f"resume: {self.path} line {i} is not a checkpoint record "
                                  f"({type(exc).__name__}: {exc}); delete the file or drop --resume") from exc
        if rewrite:
            self.path.write_text("".join(r + "\n" for r in raw))

    def _write(self, record: dict, mode: str = "a") -> None:
        with open(self.path, mode) as f:
            f.write(json.dumps(record, default=float) + "\n")

    def add_trial(self, arm: str, trial: EpisodeResult) -> None:
        with self._lock:
            self.trials.setdefault(arm, []).append(trial)
            self._write(trial_record(arm, trial))

    def add_report(self, arm: str, report: dict) -> None:
        with self._lock:
            self.reports.setdefault(arm, []).append(report)
            self._write({"type": "report", "arm": arm, "report": report})
