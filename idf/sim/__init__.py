"""The simulator core: joint integration under limits, scenario worlds, exact ground truth.

Pure numpy/pinocchio/coal (no transport, no viewer); ``services/sim`` wraps it in Zenoh.
Frames: the robot's base frame; units: m, rad, s.
"""

from idf.sim.clock import ClockMode, RealtimePacer
from idf.sim.ground_truth import Clearance, GroundTruth
from idf.sim.integrator import CommandMode, IntegratorConfig, JointCommand, JointIntegrator, JointLimits
from idf.sim.metrics import EpisodeMetrics, MetricsTracker
from idf.sim.scenario import (
    Goal,
    PointCloudObstacle,
    Randomization,
    Scenario,
    SphereObstacle,
    available_scenarios,
    load_scenario,
)
from idf.sim.schedule import CheckSchedule, ScheduleConfig
from idf.sim.simulator import SimConfig, Simulator, SimState
from idf.sim.world import ObstacleSnapshot, World

__all__ = [
    "CheckSchedule",
    "Clearance",
    "ClockMode",
    "CommandMode",
    "EpisodeMetrics",
    "Goal",
    "GroundTruth",
    "IntegratorConfig",
    "JointCommand",
    "JointIntegrator",
    "JointLimits",
    "MetricsTracker",
    "ObstacleSnapshot",
    "PointCloudObstacle",
    "RealtimePacer",
    "Randomization",
    "ScheduleConfig",
    "Scenario",
    "SimConfig",
    "SimState",
    "Simulator",
    "SphereObstacle",
    "World",
    "available_scenarios",
    "load_scenario",
]
