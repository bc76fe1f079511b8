"""Joint-space integrator of the simulator: commands in, limited motion out.

The robot is a chain of ideal, independently driven joints (no dynamics beyond the limits):
each physics step of length ``dt`` applies one piecewise-constant joint acceleration, chosen
from the active command and then clipped so that

* ``|qdd_j| <= acceleration_limits[j]``   (rad/s²)
* ``|qd_j|  <= velocity_limits[j]``       (rad/s)
* ``lower_j <= q_j <= upper_j``           (rad), approached on the braking parabola: the
  velocity towards a limit never exceeds what the acceleration limit can stop before it
  (``qd² <= 2 · amax · distance``), so a joint arrives at its limit with zero velocity and never
  overshoots. A final clamp removes round-off.

Integration is exact for a constant acceleration over the step::

    qd' = qd + qdd · dt
    q'  = q + qd · dt + ½ · qdd · dt²  (= q + ½ (qd + qd') dt)

Commands (per message, :class:`CommandMode`):

* ``VELOCITY`` — a target joint velocity, tracked through the acceleration limit (never
  teleported): ``qdd = clip((v_target − qd) / dt, ±amax)``.
* ``ACCELERATION`` — a joint acceleration, applied as is (after the limits).

Watchdog: a command is held for at most ``command_timeout`` seconds of *sim time* after it was
received (it drives the steps covering [t_received, t_received + timeout)); afterwards the integrator brakes every joint to zero velocity at its acceleration
limit (a stopped controller never leaves the robot moving).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from idf import validate
from idf.errors import ConfigError, ValidationError


class CommandMode(enum.Enum):
    """How :attr:`JointCommand.values` is read."""

    VELOCITY = "velocity"  # rad/s target joint velocities
    ACCELERATION = "acceleration"  # rad/s² joint accelerations

    @staticmethod
    def parse(value: "CommandMode | str") -> "CommandMode":
        if isinstance(value, CommandMode):
            return value
        try:
            return CommandMode(str(value).lower())
        except ValueError:
            raise ValidationError(
                f"mode: unknown command mode {value!r}; expected one of "
                f"{[m.value for m in CommandMode]}"
            ) from None


@dataclass(frozen=True)
class JointCommand:
    """A joint command as the core sees it (the shell decodes the wire message into this).

    values: (dof,) rad/s (``VELOCITY``) or rad/s² (``ACCELERATION``).
    """

    mode: CommandMode
    values: np.ndarray


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, each (dof,): position rad, velocity rad/s, acceleration rad/s²."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.lower)
        for name in ("lower", "upper", "velocity", "acceleration"):
            arr = validate.array(getattr(self, name), f"limits.{name}", (n,))
            object.__setattr__(self, name, arr)
        if np.any(self.upper < self.lower):
            raise ConfigError(f"limits: upper {self.upper} below lower {self.lower}")
        for name in ("velocity", "acceleration"):
            if np.any(getattr(self, name) <= 0):
                raise ConfigError(f"limits.{name}: expected > 0, got {getattr(self, name)}")

    @property
    def dof(self) -> int:
        return len(self.lower)

    @staticmethod
    def of_robot(robot) -> "JointLimits":
        """Limits of an :class:`idf.robot.Robot` (its acceleration limits are required)."""
        if robot.acceleration_limits is None:
            raise ConfigError(
                f"robot {robot.name!r}: the simulator needs acceleration_limits in the robot file"
            )
        return JointLimits(robot.lower, robot.upper, robot.velocity_limits, robot.acceleration_limits)


@dataclass(frozen=True)
class IntegratorConfig:
    """dt: physics step (s); command_timeout: how long a command is held (s, sim time)."""

    dt: float = 1e-3
    command_timeout: float = 0.1

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"dt: expected a positive step in s, got {self.dt!r}")
        if not (np.isfinite(self.command_timeout) and self.command_timeout > 0):
            raise ConfigError(
                f"command_timeout: expected a positive time in s, got {self.command_timeout!r}"
            )


class JointIntegrator:
    """Integrates joint commands under position, velocity and acceleration limits.

    State: ``t`` (s, sim time), ``steps`` (physics steps since the last reset), ``q`` (rad), ``qd`` (rad/s), ``qdd`` (rad/s², the acceleration
    applied during the last step). ``braking`` is True while no live command is held.
    """

    def __init__(self, limits: JointLimits, config: IntegratorConfig = IntegratorConfig()):
        self.limits = limits
        self.config = config
        self.dof = limits.dof
        self.reset(np.clip(np.zeros(self.dof), limits.lower, limits.upper))

    # ------------------------------------------------------------------------------ state
    def reset(self, q: object, qd: object | None = None, t: float = 0.0) -> None:
        """Set the state (rad, rad/s, s) and drop the held command (the robot then brakes)."""
        q = validate.array(q, "q", (self.dof,))
        validate.within_limits(q, self.limits.lower, self.limits.upper, "q")
        qd = np.zeros(self.dof) if qd is None else validate.array(qd, "qd", (self.dof,))
        over = np.abs(qd) > self.limits.velocity + 1e-12
        if np.any(over):
            j = int(np.argmax(over))
            raise ValidationError(
                f"qd: joint {j} velocity {qd[j]:.6g} rad/s exceeds its limit "
                f"{self.limits.velocity[j]:.6g} rad/s"
            )
        # the braking parabola must hold from the start, or the first step would stop the joint
        # at its limit with an unbounded deceleration: braking at amax for one step must land
        # within the stop bound
        toward_hi = qd > 0
        room = np.where(toward_hi, self.limits.upper - q, q - self.limits.lower)
        speed = np.abs(qd)
        after = np.maximum(speed - self.limits.acceleration * self.config.dt, 0.0)
        short = after > self._stop_bound(np.maximum(room, 0.0), speed) + 1e-9
        if np.any(short):
            j = int(np.argmax(short))
            raise ValidationError(
                f"qd: joint {j} velocity {qd[j]:.6g} rad/s cannot stop within its acceleration limit "
                f"{self.limits.acceleration[j]:.6g} rad/s² before its {'upper' if toward_hi[j] else 'lower'} "
                f"limit {room[j]:.6g} rad away"
            )
        self.q = q.copy()
        self.qd = qd.copy()
        self.qdd = np.zeros(self.dof)
        self.t0 = float(t)
        self.steps = 0
        self._cmd: JointCommand | None = None
        self._cmd_time = -np.inf

    @property
    def t(self) -> float:
        """Sim time (s): ``t0 + steps · dt`` (no accumulated round-off)."""
        return self.t0 + self.steps * self.config.dt

    @property
    def braking(self) -> bool:
        """True when no command is held: none received, or the step starting now would apply it
        beyond ``command_timeout`` (a command covers the sim time [t_received, t_received + timeout))."""
        return self._cmd is None or self.t - self._cmd_time >= self.config.command_timeout - 1e-12

    def command(self, mode: CommandMode | str, values: object) -> JointCommand:
        """Hold a new command from now (``t``) on; returns the validated command."""
        mode = CommandMode.parse(mode)
        values = validate.array(values, "command.values", (self.dof,))
        cmd = JointCommand(mode, values)
        self._cmd = cmd
        self._cmd_time = self.t
        return cmd

    # ------------------------------------------------------------------------------ physics
    def _stop_bound(self, distance: np.ndarray, v_toward: np.ndarray) -> np.ndarray:
        """Largest end-of-step speed towards a limit ``distance`` away (rad, ≥ 0) that still
        lets the joint stop before it at its acceleration limit, given the current speed
        ``v_toward`` towards it: solves v'² = 2 a (D − ½ (v + v') dt) for v' ≥ 0."""
        a, dt = self.limits.acceleration, self.config.dt
        disc = (a * dt) ** 2 + 8.0 * a * (distance - 0.5 * v_toward * dt)
        return np.maximum(0.0, 0.5 * (-a * dt + np.sqrt(np.maximum(disc, 0.0))))

    def step(self) -> None:
        """Advance one physics step ``dt``."""
        lim, dt = self.limits, self.config.dt
        amax = lim.acceleration
        if self.braking:
            want = -self.qd / dt
        elif self._cmd.mode is CommandMode.VELOCITY:
            target = np.clip(self._cmd.values, -lim.velocity, lim.velocity)
            want = (target - self.qd) / dt
        else:
            want = self._cmd.values
        qd_new = self.qd + np.clip(want, -amax, amax) * dt
        v_hi = np.minimum(lim.velocity, self._stop_bound(lim.upper - self.q, self.qd))
        v_lo = np.minimum(lim.velocity, self._stop_bound(self.q - lim.lower, -self.qd))
        qd_new = np.clip(qd_new, -v_lo, v_hi)
        q_new = self.q + 0.5 * (self.qd + qd_new) * dt
        clamped = (q_new > lim.upper) | (q_new < lim.lower)
        if np.any(clamped):  # round-off only: the stop bound keeps q inside
            q_new = np.clip(q_new, lim.lower, lim.upper)
            qd_new = np.where(clamped, 0.0, qd_new)
        self.qdd = (qd_new - self.qd) / dt
        self.q, self.qd = q_new, qd_new
        self.steps += 1

    def stopping_time(self) -> float:
        """Time (s) the brake needs from the current velocity: max_j |qd_j| / amax_j."""
        return float(np.max(np.abs(self.qd) / self.limits.acceleration))
