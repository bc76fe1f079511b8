"""The simulator service: :class:`idf.sim.Simulator` behind the protocol's topics and queries.

One thread owns the simulator (it is not thread safe). Zenoh callbacks and the episode-control
worker only put events into :attr:`SimService.events`; :meth:`SimService.run` takes them out
between physics steps.

Topics (key expressions and payloads from :mod:`protocol`; frames: base; SI units):

* publishes ``state`` (JointState: positions, velocities, ``stamp_ns`` = sim time, ``sequence``
  +1 per new state), ``obstacles`` (ObstacleSet: spheres with velocities, clouds), ``goal``
  (Goal) and ``sim/metrics`` (EpisodeMetrics), and a liveliness token ``alive/sim/<id>``;
* subscribes to ``command`` (JointCommand, velocity or acceleration per message);
* answers ``sim/control`` (reset, load scenario, set seed, step, read metrics).

Clocks:

* ``realtime`` — physics steps paced to the wall clock; the latest command is held (the
  integrator's watchdog brakes after ``command_timeout`` s); state published at
  ``state_rate_hz``, moving obstacles at ``obstacle_rate_hz``.
* ``lockstep`` — sim time stands still until a command answers the latest state: a
  JointCommand whose ``state_sequence`` equals the last published state's ``sequence`` (or is
  0, "unsequenced") is applied and the sim advances one ``control_period``, then publishes
  obstacles (if moving) and the new state. Commands answering an older state are ignored
  (counted), so duplicates can't advance time twice. ``Step(n)`` advances n periods with the
  held command (the watchdog runs on sim time). While idle the latest state is re-published
  every ``republish_s`` wall seconds with the *same* sequence, so a late controller gets started.
  Each state names the newest obstacle set and goal published before it
  (``JointState.obstacles_sequence`` / ``goal_sequence``, protocol 1.6): a lockstep controller
  waits for those, as they travel on other keys, so a seeded episode repeats bit for bit.

On either clock a command answering a state from before the latest reset/load/seed (its
``state_sequence`` below that episode's first state) is ignored and counted as stale.

Static obstacles and the goal are re-published every ``republish_s`` (late joiners) and right
after every reset/load/seed; metrics every ``republish_s`` and when the episode ends.
"""

from __future__ import annotations

import logging
import os
import queue
import socket
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from idf.errors import ConfigError, IdfError
from idf.robot import load_robot
from idf.sim import ClockMode, RealtimePacer, Scenario, SimConfig, Simulator, available_scenarios, load_scenario
from protocol import (
    EpisodeMetrics,
    Goal,
    InvalidArgumentError,
    JointCommand,
    JointState,
    Keys,
    LoadScenario,
    ObstacleSet,
    PointCloud,
    ReadMetrics,
    Reset,
    SetSeed,
    SimControlReply,
    SimControlRequest,
    Spheres,
    Step,
    Topics,
    UnavailableError,
    declare_alive,
    serve_sim_control,
)

log = logging.getLogger("idf.sim")
MAX_STEP_S = 60.0  # s of sim time one Step request may advance (the sim thread is busy meanwhile)


@dataclass(frozen=True)
class SimServiceConfig:
    """Settings of ``idf-sim`` (each has a CLI flag of the same name).

    rates in Hz, times in s; ``seed`` None = the nominal scenario; ``rerun_save`` an .rrd path.
    """

    scenario: str = "fig2"
    clock: str = "realtime"
    rate_hz: float = 1000.0
    state_rate_hz: float = 500.0
    obstacle_rate_hz: float = 50.0
    command_timeout: float = 0.1
    control_period: float = 0.005
    seed: int | None = None
    robot: str = "panda"
    namespace: str = "idf"
    check_mode: str = "adaptive"
    check_every: int = 20
    self_collision: bool = True
    republish_s: float = 0.5
    rerun_save: str | None = None
    rerun_spawn: bool = False
    rerun_rate_hz: float = 30.0
    sim_id: str = ""

    def __post_init__(self) -> None:
        ClockMode.parse(self.clock)
        for name in ("state_rate_hz", "obstacle_rate_hz", "rerun_rate_hz", "republish_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"{name.replace('_', '-')}: expected a positive number, got {v!r}")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0):
            raise ConfigError(f"seed: expected a non-negative integer, got {self.seed!r}")
        if self.rerun_save:  # at start, not when the recording opens (a RuntimeError from rerun)
            parent = os.path.dirname(os.path.abspath(self.rerun_save))
            if os.path.isdir(self.rerun_save) or not os.path.isdir(parent) or not os.access(parent, os.W_OK):
                raise ConfigError(f"rerun-save: cannot write {self.rerun_save!r} (expected a file path in an "
                                  f"existing, writable directory)")

    @property
    def sim_config(self) -> SimConfig:
        return SimConfig(rate_hz=self.rate_hz, command_timeout=self.command_timeout,
                         control_period=self.control_period, check_mode=self.check_mode,
                         check_every=self.check_every, self_collision=self.self_collision)


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _scenario_from(action: LoadScenario) -> Scenario:
    if action.name is not None:
        # over the network, a name only: no paths into the sim host's file system (a file's
        # content can be sent as text)
        names = available_scenarios()
        if action.name not in names:
            raise InvalidArgumentError(f"load_scenario.name: {action.name!r} unknown; expected one of {names} "
                                       "(or send a scenario file's content as text)")
        return load_scenario(action.name)
    return Scenario.from_toml(action.text, "<load_scenario text>")


class SimService:
    """The Zenoh shell around one :class:`Simulator` (see the module docstring)."""

    def __init__(self, session, config: SimServiceConfig, robot=None):
        self.config = config
        self.clock = ClockMode.parse(config.clock)
        self.robot = robot or load_robot(config.robot)
        self.sim = Simulator(self.robot, load_scenario(config.scenario), config.sim_config, seed=config.seed)
        self.keys = Keys(config.robot, config.namespace)
        self.sim_id = config.sim_id or f"{socket.gethostname()}-{os.getpid()}".replace("/", "-")
        self.events: queue.Queue = queue.Queue()
        self.stats = {"commands": 0, "stale_commands": 0, "rejected_commands": 0, "states": 0, "steps": 0,
                      "slips": 0}
        self._state_seq = 0
        self._obstacle_seq = 0
        self._episode_seq = 0  # sequence of the current episode's first state
        self._goal_seq = 0
        self._last_state: JointState | None = None
        self._last_state_put = time.monotonic()  # wall time of the last state put (new or re-published)
        self._was_done = False
        self._rebase = True
        self._rerun = None
        topics = Topics(session, keys=self.keys, dof=self.robot.dof)
        self._state_pub = topics.state_publisher()
        self._obstacle_pub = topics.obstacles_publisher()
        self._goal_pub = topics.goal_publisher()
        self._metrics_pub = topics.metrics_publisher()
        self._commands = topics.command_subscriber(callback=lambda m: self.events.put(("command", m)))
        self._control = serve_sim_control(session, self.keys, self._on_control, dof=self.robot.dof)
        self._token = declare_alive(session, self.keys, "sim", self.sim_id)
        if config.rerun_save or config.rerun_spawn:
            from services.sim.rerun_log import RerunLog

            self._rerun = RerunLog(self.sim, config.rerun_save, config.rerun_spawn, config.rerun_rate_hz)

    # ------------------------------------------------------------------------------ messages
    def joint_state(self) -> JointState:
        st = self.sim.state()
        return JointState(positions=st.q, velocities=st.qd, stamp_ns=_ns(st.t), sequence=self._state_seq,
                          obstacles_sequence=self._obstacle_seq, goal_sequence=self._goal_seq)

    def obstacle_set(self) -> ObstacleSet:
        obs = self.sim.obstacles()
        spheres = None
        if len(obs.sphere_names):
            spheres = Spheres(obs.sphere_centers, obs.sphere_radii, obs.sphere_velocities)
        clouds = tuple(PointCloud(c.points.astype(np.float32), c.name) for c in obs.clouds)
        self._obstacle_seq += 1
        return ObstacleSet(spheres=spheres, clouds=clouds, stamp_ns=_ns(obs.t), sequence=self._obstacle_seq)

    def goal(self) -> Goal:
        g = self.sim.scenario.goal
        self._goal_seq += 1
        quat = g.orientation if g.orientation is not None else np.array([0.0, 0.0, 0.0, 1.0])
        return Goal(position=g.position, quaternion_xyzw=quat, position_only=g.orientation is None,
                    position_tolerance_m=g.position_tolerance, orientation_tolerance_rad=g.orientation_tolerance,
                    stamp_ns=_ns(self.sim.t), sequence=self._goal_seq)

    def episode_metrics(self) -> EpisodeMetrics:
        m = self.sim.metrics()
        periods = self.sim.integrator.steps // self.sim.config.steps_per_period
        return EpisodeMetrics(
            scenario=m.scenario, seed=m.seed or 0, sim_time_s=m.sim_time, steps=periods,
            min_clearance_m=m.min_clearance if np.isfinite(m.min_clearance) else None,
            collision_count=m.collisions, reached=m.reached, time_to_goal_s=m.time_to_goal,
            at_goal_since_s=m.at_goal_since,
            self_collision_count=m.self_collisions,
            min_self_clearance_m=m.min_self_clearance if np.isfinite(m.min_self_clearance) else None,
            stamp_ns=_ns(self.sim.t),
        )

    # ------------------------------------------------------------------------------ publishing
    def publish_state(self, new: bool = True) -> None:
        """Publish the current state (``new``: with the next sequence number)."""
        if new or self._last_state is None:
            self._state_seq += 1
            self._last_state = self.joint_state()
        self._state_pub.put(self._last_state)
        self._last_state_put = time.monotonic()
        self.stats["states"] += 1

    def publish_world(self) -> None:
        self._obstacle_pub.put(self.obstacle_set())
        self._goal_pub.put(self.goal())

    def publish_metrics(self) -> None:
        self._metrics_pub.put(self.episode_metrics())

    def _after_episode_change(self) -> None:
        """A reset, load or seed: sim time restarts at 0, so the schedules restart too."""
        self._rebase = True
        if self._rerun is not None:
            self._rerun.log_scenario()
        self._was_done = False
        self.publish_world()
        self.publish_metrics()
        self.publish_state()
        self._episode_seq = self._state_seq  # commands answering an earlier episode's states are stale

    # ------------------------------------------------------------------------------ control
    def _on_control(self, req: SimControlRequest) -> SimControlReply:
        """Runs on the protocol's worker thread: hand the request to the sim thread and wait."""
        fut: Future = Future()
        self.events.put(("control", req, fut))
        try:
            return fut.result(timeout=120.0)
        except TimeoutError:
            raise UnavailableError("simulator loop did not answer within 120 s") from None

    def _handle_control(self, req: SimControlRequest) -> SimControlReply:
        a = req.action
        try:
            if isinstance(a, Reset):
                self.sim.reset(a.positions, a.velocities)
                self._after_episode_change()
            elif isinstance(a, LoadScenario):
                self.sim.load(_scenario_from(a), self.sim.seed)
                self._after_episode_change()
            elif isinstance(a, SetSeed):
                self.sim.set_seed(int(a.seed))
                self._after_episode_change()
            elif isinstance(a, Step):
                if self.clock is not ClockMode.LOCKSTEP:
                    raise InvalidArgumentError("step: only with --clock lockstep (the realtime clock runs by itself)")
                most = int(MAX_STEP_S / self.sim.config.control_period + 1e-9)
                if a.periods > most:
                    raise InvalidArgumentError(
                        f"step.periods: {a.periods} periods of {self.sim.config.control_period:g} s, expected at "
                        f"most {most} ({MAX_STEP_S:g} s of sim time per request; send several)")
                for _ in range(a.periods):
                    self._advance_period()
            elif not isinstance(a, ReadMetrics):
                raise InvalidArgumentError(f"action: unsupported {type(a).__name__}")
        except ConfigError as exc:  # a bad scenario name or text is the client's error
            raise InvalidArgumentError(str(exc)) from None
        return SimControlReply(request_id=req.request_id, state=self.joint_state(), metrics=self.episode_metrics())

    def _dispatch(self, event: tuple) -> None:
        kind = event[0]
        if kind == "command":
            self._on_command(event[1])
        elif kind == "control":
            _, req, fut = event
            try:
                fut.set_result(self._handle_control(req))
            except Exception as exc:  # noqa: BLE001 - becomes an error reply in the worker
                fut.set_exception(exc)

    def _apply(self, cmd: JointCommand) -> None:
        self.sim.command(cmd.mode.value, cmd.values)
        self.stats["commands"] += 1

    def _on_command(self, cmd: JointCommand) -> None:
        try:
            if self.clock is ClockMode.LOCKSTEP:
                if cmd.state_sequence not in (0, self._state_seq):
                    self.stats["stale_commands"] += 1
                    return
                self._apply(cmd)
                self._advance_period()
            else:
                if 0 < cmd.state_sequence < self._episode_seq:  # planned before the reset
                    self.stats["stale_commands"] += 1
                    return
                self._apply(cmd)
        except IdfError as exc:
            self.stats["rejected_commands"] += 1
            log.warning("rejected a command: %s", exc)

    # ------------------------------------------------------------------------------ stepping
    def _step(self, n: int) -> None:
        self.sim.step(n)
        self.stats["steps"] += n
        if self._rerun is not None:
            self._rerun.maybe_log()
        if self.sim.done and not self._was_done:
            self._was_done = True
            self.publish_metrics()
            log.info("episode done: %s", self.sim.metrics())

    def _advance_period(self) -> None:
        for _ in range(self.sim.config.steps_per_period):
            self._step(1)
        if self.sim.world.has_moving:
            self._obstacle_pub.put(self.obstacle_set())
        self.publish_state()

    # ------------------------------------------------------------------------------ loops
    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set."""
        self._after_episode_change()
        log.info("idf-sim %s ready: scenario %r seed %s, clock %s, %g Hz physics, keys %s/*",
                 self.sim_id, self.sim.scenario.name, self.sim.seed, self.clock.value,
                 self.sim.config.rate_hz, self.keys.prefix)
        if self.clock is ClockMode.LOCKSTEP:
            self._run_lockstep(stop)
        else:
            self._run_realtime(stop)

    def _periodic(self, now: float) -> None:
        if now >= self._next_republish:
            self._next_republish = now + self.config.republish_s
            self.publish_world()
            self.publish_metrics()
            # idle = no state went out (control polls and stale commands do not advance time)
            if self.clock is ClockMode.LOCKSTEP and now - self._last_state_put >= self.config.republish_s:
                self.publish_state(new=False)

    def _run_lockstep(self, stop: threading.Event) -> None:
        self._next_republish = time.monotonic() + self.config.republish_s
        while not stop.is_set():
            try:
                event = self.events.get(timeout=0.05)
            except queue.Empty:
                event = None
            if event is not None:
                self._dispatch(event)
            self._periodic(time.monotonic())

    def _run_realtime(self, stop: threading.Event) -> None:
        cfg = self.config
        self._pacer = RealtimePacer(self.sim.config.dt)
        self._next_republish = time.monotonic() + cfg.republish_s
        next_state = next_obstacles = 0.0  # sim time
        while not stop.is_set():
            while True:  # everything that arrived since the last step
                try:
                    self._dispatch(self.events.get_nowait())
                except queue.Empty:
                    break
            if self._rebase:  # a new episode: sim time is back at 0
                self._rebase = False
                self._pacer.restart()
                next_state = next_obstacles = self.sim.t
            n = self._pacer.due()
            for _ in range(n):
                self._step(1)
                t = self.sim.t
                if t + 1e-12 >= next_state:
                    next_state = max(next_state + 1.0 / cfg.state_rate_hz, t)
                    self.publish_state()
                if self.sim.world.has_moving and t + 1e-12 >= next_obstacles:
                    next_obstacles = max(next_obstacles + 1.0 / cfg.obstacle_rate_hz, t)
                    self._obstacle_pub.put(self.obstacle_set())
            self._pacer.done(n)
            self.stats["slips"] = self._pacer.slips
            self._periodic(time.monotonic())
            wait = self._pacer.time_to_next()
            if wait > 0:
                try:  # sleep until the next step, waking up for a command
                    self._dispatch(self.events.get(timeout=wait))
                except queue.Empty:
                    pass

    # ------------------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Undeclare everything (the controller sees the token go) and finish the recording."""
        for close in (self._control.close, self._commands.close, self._token.undeclare,
                      self._state_pub.close, self._obstacle_pub.close, self._goal_pub.close,
                      self._metrics_pub.close):
            try:
                close()
            except Exception:  # noqa: BLE001 - best effort on the way out
                log.exception("closing %s", close)
        if self._rerun is not None:
            self._rerun.close()
        log.info("idf-sim %s stopped: %s", self.sim_id, self.stats)
