"""Clocks of the simulator: how sim time relates to wall time.

* ``lockstep`` — sim time advances only when the shell says so (one control period per
  command received, or N periods on a step request). Deterministic and independent of the
  machine's speed; nothing here is needed for it.
* ``realtime`` — :class:`RealtimePacer` tells the shell how many physics steps are due so that
  sim time tracks the wall clock (``time.monotonic``). When the machine cannot keep up, it runs
  due steps back to back; if it falls more than ``max_lag`` s behind, it drops the backlog
  (sim time slips, counted in :attr:`RealtimePacer.slips`) instead of spiralling.
"""

from __future__ import annotations

import enum
import time
from typing import Callable

from idf.errors import ConfigError


class ClockMode(enum.Enum):
    REALTIME = "realtime"
    LOCKSTEP = "lockstep"

    @staticmethod
    def parse(value: "ClockMode | str") -> "ClockMode":
        if isinstance(value, ClockMode):
            return value
        try:
            return ClockMode(str(value).lower())
        except ValueError:
            raise ConfigError(f"clock: unknown {value!r}; expected one of {[c.value for c in ClockMode]}") from None


class RealtimePacer:
    """Paces physics steps of ``dt`` s to the wall clock."""

    def __init__(self, dt: float, max_lag: float = 0.05, max_batch: int = 50,
                 now: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        if not dt > 0:
            raise ConfigError(f"dt: expected a positive step in s, got {dt!r}")
        self.dt, self.max_lag, self.max_batch = float(dt), float(max_lag), int(max_batch)
        self._now, self._sleep = now, sleep
        self.slips = 0  # backlogs dropped since construction
        self.restart()

    def restart(self) -> None:
        """Start counting from now (call after a reset or a pause)."""
        self._t0 = self._now()
        self._done = 0
        self.lag = 0.0

    def due(self) -> int:
        """Number of steps to run now (≤ ``max_batch``); call :meth:`done` after running them."""
        target = int((self._now() - self._t0) / self.dt)
        behind = target - self._done
        self.lag = max(0.0, behind * self.dt)
        if behind * self.dt > self.max_lag:
            self._done = target - 1  # drop the backlog, run one
            self.slips += 1
            return 1
        return max(0, min(behind, self.max_batch))

    def done(self, n: int) -> None:
        self._done += int(n)

    def time_to_next(self) -> float:
        """Seconds until the next step is due (≤ 0: due now)."""
        return self._t0 + (self._done + 1) * self.dt - self._now()

    def wait(self, limit: float | None = None) -> None:
        """Sleep until the next step is due (at most ``limit`` s)."""
        delay = self.time_to_next()
        if limit is not None:
            delay = min(delay, limit)
        if delay > 0:
            self._sleep(delay)
