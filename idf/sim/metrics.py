"""Episode metrics: clearance, collisions and goal reaching, accumulated over one episode.

Definitions (times in s of sim time, distances in m):

* ``min_clearance`` — the smallest ground-truth clearance (over links and obstacles) seen at
  any evaluated step of the episode; ``inf`` when the world has no obstacle.
* ``collisions`` — collision *events*: the number of times the robot went from free
  (clearance ≥ 0) into collision (clearance < 0) between consecutive evaluations. A long
  contact counts once; ``collision_steps`` counts the physics steps spent in collision and
  ``collision_time`` their duration (steps × dt).
* ``self_collisions`` — the same for the robot's own links (:mod:`idf.self_collision`):
  events of two links that can touch going into contact (self-clearance ``≤ 0``), with
  ``self_collision_steps``; ``min_self_clearance`` the episode's smallest self-clearance and
  ``min_self_clearance_links`` its pair of link indices (``inf`` / ``(-1, -1)`` when not watched).
* ``reached`` / ``time_to_goal`` — the first time the end-effector was within both the
  position and the orientation tolerance of the goal (``None`` until then). Reaching does not
  end the episode and a later departure does not undo it.
* ``at_goal_since`` — while the end effector is within both tolerances, the time of its latest
  entry (``None`` while outside): the goal has been held continuously (at every physics step)
  for ``sim_time − at_goal_since``.
* The episode ends at ``duration``; afterwards the metrics stop changing (``done``) while the
  simulation itself continues.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from idf.self_collision import SelfClearance
from idf.sim.ground_truth import Clearance
from idf.sim.scenario import Goal


@dataclass(frozen=True)
class EpisodeMetrics:
    """A snapshot of an episode's metrics (see the module docstring for the definitions)."""

    sim_time: float = 0.0
    steps: int = 0
    done: bool = False
    min_clearance: float = float("inf")
    min_clearance_link: int = -1
    min_clearance_time: float = float("nan")
    link_min_clearance: tuple[float, ...] = ()
    collisions: int = 0
    collision_steps: int = 0
    collision_time: float = 0.0
    in_collision: bool = False
    self_collisions: int = 0
    self_collision_steps: int = 0
    in_self_collision: bool = False
    min_self_clearance: float = float("inf")
    min_self_clearance_links: tuple[int, int] = (-1, -1)
    self_evaluations: int = 0
    reached: bool = False
    time_to_goal: float | None = None
    at_goal_since: float | None = None
    position_error: float = float("nan")
    orientation_error: float = float("nan")
    evaluations: int = 0
    seed: int | None = None
    scenario: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def _count_contact(m: dict, hit: bool, steps: int, events: str, steps_key: str, inside: str) -> None:
    """One evaluation's contact bookkeeping: ``steps`` more steps in contact while ``hit``, one
    more event when free → contact (a long contact counts once)."""
    if hit:
        m[steps_key] += int(steps)
        if not m[inside]:
            m[events] += 1
    m[inside] = hit


@dataclass
class MetricsTracker:
    """Accumulates :class:`EpisodeMetrics` from per-step goal checks and clearance results."""

    goal: Goal
    duration: float
    num_links: int
    scenario: str = ""
    seed: int | None = None
    _m: dict = field(default_factory=dict, init=False)
    _link_min: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._m = asdict(EpisodeMetrics(scenario=self.scenario, seed=self.seed))
        self._link_min = np.full(self.num_links, np.inf)

    @property
    def done(self) -> bool:
        return self._m["done"]

    def update_goal(self, t: float, steps: int, ee_pose: np.ndarray) -> None:
        """Record the end-effector pose (4, 4, base frame) at sim time ``t``."""
        if self._m["done"]:
            return
        m = self._m
        m["sim_time"], m["steps"] = float(t), int(steps)
        pos_err, rot_err = self.goal.errors(ee_pose)
        m["position_error"], m["orientation_error"] = pos_err, rot_err
        inside = bool(self.goal.reached(ee_pose))
        if inside and not m["reached"]:
            m["reached"], m["time_to_goal"] = True, float(t)
        if not inside:
            m["at_goal_since"] = None
        elif m["at_goal_since"] is None:
            m["at_goal_since"] = float(t)
        if t >= self.duration - 1e-12:
            m["done"] = True

    @property
    def min_clearance(self) -> float:
        return self._m["min_clearance"]

    def update_clearance(self, clearance: Clearance, steps: int, dt: float) -> None:
        """Record one ground-truth evaluation that stands for ``steps`` physics steps of ``dt`` s
        (1 under the adaptive schedule: the skipped steps are provably collision-free)."""
        if self._m["done"]:
            return
        m = self._m
        m["evaluations"] += 1
        self._link_min = np.minimum(self._link_min, clearance.links)
        m["link_min_clearance"] = tuple(float(x) for x in self._link_min)
        cmin = clearance.minimum
        if cmin < m["min_clearance"]:
            m["min_clearance"] = cmin
            m["min_clearance_link"] = clearance.closest_link
            m["min_clearance_time"] = float(clearance.t)
        _count_contact(m, clearance.collision, steps, "collisions", "collision_steps", "in_collision")
        m["collision_time"] = m["collision_steps"] * float(dt)

    @property
    def min_self_clearance(self) -> float:
        return self._m["min_self_clearance"]

    def update_self_clearance(self, clearance: SelfClearance, steps: int) -> None:
        """Record one self-clearance evaluation standing for ``steps`` physics steps."""
        if self._m["done"]:
            return
        m = self._m
        m["self_evaluations"] += 1
        if clearance.minimum < m["min_self_clearance"]:
            m["min_self_clearance"] = clearance.minimum
            m["min_self_clearance_links"] = tuple(clearance.links)
        _count_contact(m, clearance.collision, steps, "self_collisions", "self_collision_steps", "in_self_collision")

    def snapshot(self) -> EpisodeMetrics:
        return EpisodeMetrics(**self._m)
