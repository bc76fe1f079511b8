"""The simulator core: integrator + world + exact ground truth + episode metrics.

Transport- and clock-free: the service shell decides *when* to call :meth:`Simulator.step`
(real time or lockstep, see :mod:`idf.sim.clock`). Not thread safe: drive it from one thread.

Ground truth: the exact clearance (:mod:`idf.sim.ground_truth`) is evaluated on the schedule
of :mod:`idf.sim.schedule` — by default adaptively, as often as needed to never miss a
collision or a new minimum clearance below 0.1 m (every step when close, up to every
``check_every`` steps when far). Step 0 (after a reset) always evaluates. :attr:`clearance`
is the latest evaluation (its ``t`` says when). The goal is checked at every step.

Self-collision (:mod:`idf.self_collision`, on by default) has a schedule of its own: the
distance between two links changes only through the joints between them, at most as fast as a
robot point moves, so the same bound never misses a contact between two of the robot's links
and keeps the episode's minimum self-clearance exact below ``self_exact_below``.
:attr:`self_clearance` is the latest self evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from idf.errors import ConfigError
from idf.self_collision import SelfClearance, SelfCollisionCheck
from idf.sim.ground_truth import GroundTruth
from idf.sim.integrator import CommandMode, IntegratorConfig, JointIntegrator, JointLimits
from idf.sim.metrics import EpisodeMetrics, MetricsTracker
from idf.sim.scenario import Scenario
from idf.sim.schedule import CheckSchedule, ScheduleConfig, joint_reach, obstacle_speed
from idf.sim.world import ObstacleSnapshot, World


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings.

    rate_hz: physics rate (Hz); command_timeout: how long a command is held (s, sim time);
    control_period: sim time one lockstep advance covers (s, a whole number of physics steps);
    check_mode: ``"adaptive"`` or ``"fixed"`` ground-truth schedule; check_every: the longest
    interval between evaluations (adaptive) or the interval (fixed), in physics steps;
    exact_below: m, the adaptive schedule's exactness bound on the minimum clearance;
    cloud_method: ``"bvh"`` (exact, coal-pruned) or ``"brute"``; self_collision: watch the
    robot's own links too; self_exact_below: m, the self schedule's exactness bound (the
    Panda's links sit 10–15 cm apart in ordinary poses: a lower bound than the obstacles' keeps
    the self checks rare there).
    """

    rate_hz: float = 1000.0
    command_timeout: float = 0.1
    control_period: float = 0.005
    check_mode: str = "adaptive"
    check_every: int = 20
    exact_below: float = 0.1
    cloud_method: str = "bvh"
    self_collision: bool = True
    self_exact_below: float = 0.02

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(f"rate_hz: expected a positive rate in Hz, got {self.rate_hz!r}")
        if not (np.isfinite(self.control_period) and self.control_period > 0):
            raise ConfigError(f"control_period: expected a positive time in s, got {self.control_period!r}")
        n = self.control_period * self.rate_hz
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ConfigError(
                f"control_period: {self.control_period} s is not a whole number of physics steps "
                f"of {1.0 / self.rate_hz} s (rate_hz={self.rate_hz})"
            )
        self.schedule
        self.self_schedule
        IntegratorConfig(1.0 / self.rate_hz, self.command_timeout)  # validates command_timeout

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def schedule(self) -> ScheduleConfig:
        return ScheduleConfig(self.check_mode, self.check_every, self.exact_below)

    @property
    def self_schedule(self) -> ScheduleConfig:
        return ScheduleConfig(self.check_mode, self.check_every, self.self_exact_below)

    @property
    def steps_per_period(self) -> int:
        return int(round(self.control_period * self.rate_hz))


@dataclass(frozen=True)
class SimState:
    """Joint state at sim time ``t`` (s): q rad, qd rad/s, qdd rad/s² (last step), steps since
    reset, and whether the watchdog is braking (no live command)."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    steps: int
    braking: bool


class Simulator:
    """One robot in one scenario world.

    ``scenario`` is the nominal scenario; the episode runs ``scenario.randomized(seed)``.
    ``distance``: the exact distance object (default ``ExactDistance(robot)``).

    Attributes: ``scenario`` (the randomized one), ``world``, ``clearance`` (latest
    :class:`~idf.sim.ground_truth.Clearance`), ``evaluations`` (exact evaluations so far).
    """

    def __init__(self, robot, scenario: Scenario, config: SimConfig = SimConfig(),
                 distance=None, seed: int | None = None):
        self.robot = robot
        self.config = config
        self.ground_truth = GroundTruth(robot, distance, config.cloud_method)
        self.integrator = JointIntegrator(
            JointLimits.of_robot(robot), IntegratorConfig(config.dt, config.command_timeout)
        )
        self._reach = joint_reach(robot)
        self.self_check = SelfCollisionCheck(robot) if config.self_collision else None
        self.self_schedule = CheckSchedule(self._reach, self.integrator.limits, config.dt, 0.0,
                                           config.self_schedule)
        self.self_clearance = SelfClearance.empty(0.0)
        self.evaluations = 0  # exact ground-truth evaluations since construction
        self.self_evaluations = 0  # exact self-clearance evaluations since construction
        self.load(scenario, seed)

    # ------------------------------------------------------------------------------ episode
    def load(self, scenario: Scenario, seed: int | None = None) -> SimState:
        """Switch to a new nominal scenario, randomized with ``seed``, and reset."""
        if scenario.robot != self.robot.name:
            raise ConfigError(f"scenario {scenario.name!r} is for robot {scenario.robot!r}, "
                              f"the simulator runs {self.robot.name!r}")
        if len(scenario.start) != self.robot.dof:
            raise ConfigError(f"scenario {scenario.name!r}: start has {len(scenario.start)} joints, "
                              f"robot {self.robot.name!r} has {self.robot.dof}")
        self.robot.check_q(scenario.start, f"scenario {scenario.name!r} start")
        self.base_scenario = scenario
        return self.set_seed(seed)

    def set_seed(self, seed: int | None) -> SimState:
        """Re-randomize the nominal scenario with ``seed`` (None: nominal) and reset."""
        self.scenario = self.base_scenario.randomized(seed)
        self.world = World(self.scenario)
        self.schedule = CheckSchedule(self._reach, self.integrator.limits, self.config.dt,
                                      obstacle_speed(self.scenario.spheres), self.config.schedule)
        self.metrics_tracker = MetricsTracker(self.scenario.goal, self.scenario.duration,
                                              self.robot.num_links, self.scenario.name, seed)
        return self.reset()

    @property
    def seed(self) -> int | None:
        return self.scenario.seed

    def reset(self, q: object | None = None, qd: object | None = None) -> SimState:
        """Restart the episode at sim time 0 from ``q`` (rad; default the scenario's start,
        clipped into the limits) with velocity ``qd`` (default 0); metrics are cleared."""
        if q is None:
            q = np.clip(self.scenario.start, self.robot.lower, self.robot.upper)
        else:
            q = self.robot.check_q(q, "q")
        self.integrator.reset(q, qd)
        self.metrics_tracker.reset()
        self._observe(force=True)
        return self.state()

    # ------------------------------------------------------------------------------ stepping
    def command(self, mode: CommandMode | str, values: object) -> None:
        """Hold a joint velocity (rad/s) or acceleration (rad/s²) command from now on."""
        self.integrator.command(mode, values)

    def step(self, n: int = 1) -> SimState:
        """Advance ``n`` physics steps."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ConfigError(f"n: expected a non-negative number of steps, got {n!r}")
        for _ in range(int(n)):
            self.integrator.step()
            self._observe()
        return self.state()

    def advance_period(self, periods: int = 1) -> SimState:
        """Advance ``periods`` lockstep control periods (``control_period`` s each)."""
        return self.step(int(periods) * self.config.steps_per_period)

    def _observe(self, force: bool = False) -> None:
        it = self.integrator
        q, t = it.q, it.t
        if force or it.steps >= self._next_check:
            self.clearance = self.ground_truth.evaluate(q, self.world.at(t))
            self.evaluations += 1
            fixed = self.config.check_mode == "fixed"
            self.metrics_tracker.update_clearance(self.clearance, self.config.check_every if fixed else 1,
                                                  self.config.dt)
            self._next_check = it.steps + self.schedule.interval(
                self.clearance.minimum, it.qd, self.metrics_tracker.min_clearance)
        if self.self_check is not None and (force or it.steps >= self._next_self_check):
            self.self_clearance = self.self_check.evaluate(q, t)
            self.self_evaluations += 1
            fixed = self.config.check_mode == "fixed"
            self.metrics_tracker.update_self_clearance(self.self_clearance, self.config.check_every if fixed else 1)
            self._next_self_check = it.steps + self.self_schedule.interval(
                self.self_clearance.minimum, it.qd, self.metrics_tracker.min_self_clearance)
        self.metrics_tracker.update_goal(t, it.steps, self.robot.ee_pose(q))

    # ------------------------------------------------------------------------------ reading
    @property
    def t(self) -> float:
        return self.integrator.t

    def state(self) -> SimState:
        it = self.integrator
        return SimState(it.t, it.q.copy(), it.qd.copy(), it.qdd.copy(), it.steps, it.braking)

    def obstacles(self) -> ObstacleSnapshot:
        """Obstacles at the current sim time."""
        return self.world.at(self.t)

    def metrics(self) -> EpisodeMetrics:
        return self.metrics_tracker.snapshot()

    @property
    def done(self) -> bool:
        """True once the episode duration has elapsed."""
        return self.metrics_tracker.done
