"""Scenario files: the world, the start configuration and the goal of one episode (TOML).

Frames and units: every position is in the robot's base frame (``panda_link0``), in metres;
angles in radians, times in seconds, frequencies in Hz. Quaternions are ``[x, y, z, w]``
(Eigen/pinocchio coefficient order, scipy's default), normalized on load.

A file (see ``services/sim/scenarios/fig2.toml`` for a documented example)::

    name = "fig2"
    duration = 12.0                       # s, episode length (metrics stop there)
    start = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]   # rad, one per joint

    [goal]
    position = [0.3, 0.45, 0.45]          # m, end-effector (robot ee_frame) origin
    orientation = [1.0, 0.0, 0.0, 0.0]    # [x, y, z, w]; omit for a position-only goal
    position_tolerance = 0.01             # m
    orientation_tolerance = 0.1           # rad, angle of R_goalᵀ R_ee

    [[spheres]]                           # any number
    center = [0.45, 0.0, 0.45]            # m, c0
    radius = 0.08                         # m
    motion = "sinusoid"                   # "static" | "sinusoid" | "linear"
    axis = [0, 0, 1]                      # sinusoid: c(t) = c0 + amplitude·sin(2π f t + φ)·axis
    amplitude = 0.2                       # m
    frequency = 0.25                      # Hz
    phase = 0.0                           # rad
    # linear:  c(t) = c0 + velocity · min(t, stop_time); velocity = [vx, vy, vz] m/s

    [[point_clouds]]                      # static clouds, any number
    shape = "box"                         # points uniform by area on an axis-aligned box
    center = [0.6, 0.0, -0.02]            # m
    size = [0.6, 1.0, 0.04]               # m, full edge lengths
    faces = ["+z"]                        # of "+x -x +y -y +z -z"; default all six
    count = 1500                          # points
    seed = 0                              # sampling seed
    # shape = "points": points = [[x, y, z], ...] given explicitly

    [randomize]                           # what a seed changes (Scenario.randomized)
    goal_position = [0.05, 0.05, 0.05]    # m, uniform ± half-width per axis
    sphere_phase = true                   # phases uniform in [0, 2π)
    sphere_frequency = 0.1                # relative, f · U(1 − x, 1 + x)
    start = 0.0                           # rad, uniform ± per joint (clipped to limits later)
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from idf.errors import ConfigError

MOTIONS = ("static", "sinusoid", "linear")
FACES = ("+x", "-x", "+y", "-y", "+z", "-z")
CLOUD_SHAPES = ("box", "points")
# what one ObstacleSet message may carry (protocol/limits.py: max_spheres — spheres, and clouds —
# and max_cloud_points; a test keeps them equal): a scenario beyond them would be published but
# refused by every peer
MAX_SPHERES = 65_536
MAX_CLOUD_POINTS = 1 << 20


def _vec(raw: dict, key: str, where: str, n: int = 3, default: Any = None) -> np.ndarray:
    if key not in raw:
        if default is None:
            raise ConfigError(f"{where}: missing {key!r} (expected {n} numbers)")
        return np.array(default, dtype=np.float64)
    try:
        arr = np.array(raw[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key}: expected {n} numbers, got {raw[key]!r}") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where}.{key}: expected {n} finite numbers, got {raw[key]!r}")
    return arr


def _num(raw: dict, key: str, where: str, default: float | None = None, lo: float | None = None,
         lo_open: bool = False) -> float:
    if key not in raw:
        if default is None:
            raise ConfigError(f"{where}: missing {key!r} (a number)")
        return float(default)
    val = raw[key]
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not np.isfinite(val):
        raise ConfigError(f"{where}.{key}: expected a finite number, got {val!r}")
    if lo is not None and (val <= lo if lo_open else val < lo):
        raise ConfigError(f"{where}.{key}: expected {'>' if lo_open else '>='} {lo}, got {val!r}")
    return float(val)


def _unknown(raw: dict, allowed: set[str], where: str) -> None:
    extra = set(raw) - allowed
    if extra:
        raise ConfigError(f"{where}: unknown keys {sorted(extra)}; expected some of {sorted(allowed)}")


@dataclass(frozen=True)
class SphereObstacle:
    """A sphere of ``radius`` (m) whose center moves as ``motion`` says (base frame, m)."""

    name: str
    center: np.ndarray  # (3,) c0, m
    radius: float  # m
    motion: str = "static"
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # unit (3,)
    amplitude: float = 0.0  # m
    frequency: float = 0.0  # Hz
    phase: float = 0.0  # rad
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s (linear)
    stop_time: float = float("inf")  # s (linear)

    def center_at(self, t: float) -> np.ndarray:
        """Center (3,) m at time ``t`` s."""
        if self.motion == "sinusoid":
            w = 2.0 * np.pi * self.frequency
            return self.center + self.amplitude * np.sin(w * t + self.phase) * self.axis
        if self.motion == "linear":
            return self.center + self.velocity * min(t, self.stop_time)
        return self.center.copy()

    def velocity_at(self, t: float) -> np.ndarray:
        """Center velocity (3,) m/s at time ``t`` s."""
        if self.motion == "sinusoid":
            w = 2.0 * np.pi * self.frequency
            return self.amplitude * w * np.cos(w * t + self.phase) * self.axis
        if self.motion == "linear" and t < self.stop_time:
            return self.velocity.copy()
        return np.zeros(3)

    @staticmethod
    def from_dict(raw: dict, where: str, index: int) -> "SphereObstacle":
        _unknown(raw, {"name", "center", "radius", "motion", "axis", "amplitude", "frequency",
                       "phase", "velocity", "stop_time"}, where)
        motion = raw.get("motion", "static")
        if motion not in MOTIONS:
            raise ConfigError(f"{where}.motion: unknown {motion!r}; expected one of {list(MOTIONS)}")
        axis = _vec(raw, "axis", where, default=[0.0, 0.0, 1.0])
        if np.linalg.norm(axis) < 1e-9:
            raise ConfigError(f"{where}.axis: expected a non-zero direction, got {raw['axis']!r}")
        return SphereObstacle(
            name=str(raw.get("name", f"sphere{index}")),
            center=_vec(raw, "center", where),
            radius=_num(raw, "radius", where, lo=0.0, lo_open=True),
            motion=motion,
            axis=axis / np.linalg.norm(axis),
            amplitude=_num(raw, "amplitude", where, default=0.0),
            frequency=_num(raw, "frequency", where, default=0.0, lo=0.0),
            phase=_num(raw, "phase", where, default=0.0),
            velocity=_vec(raw, "velocity", where, default=[0.0, 0.0, 0.0]),
            stop_time=(float("inf") if raw.get("stop_time", float("inf")) == float("inf")
                       else _num(raw, "stop_time", where, lo=0.0)),
        )


@dataclass(frozen=True)
class PointCloudObstacle:
    """A static point cloud (P, 3) m in the base frame, sampled once from its description."""

    name: str
    points: np.ndarray  # (P, 3)
    shape: str = "points"
    center: np.ndarray | None = None  # box: (3,) m
    size: np.ndarray | None = None  # box: (3,) full edge lengths, m
    faces: tuple[str, ...] = FACES
    seed: int = 0

    @staticmethod
    def sample_box_surface(center: np.ndarray, size: np.ndarray, faces: tuple[str, ...],
                           count: int, rng: np.random.Generator) -> np.ndarray:
        """``count`` points uniform by area on the chosen faces of an axis-aligned box."""
        half = 0.5 * np.asarray(size, dtype=np.float64)
        areas = []
        for f in faces:
            ax = "xyz".index(f[1])
            others = [i for i in range(3) if i != ax]
            areas.append(4.0 * half[others[0]] * half[others[1]])
        areas = np.array(areas)
        if areas.sum() <= 0:
            raise ConfigError(f"point cloud box: faces {list(faces)} of size {list(size)} have no area")
        which = rng.choice(len(faces), size=count, p=areas / areas.sum())
        pts = rng.uniform(-half, half, size=(count, 3))
        for i, f in enumerate(faces):
            ax = "xyz".index(f[1])
            pts[which == i, ax] = half[ax] if f[0] == "+" else -half[ax]
        return pts + center

    @staticmethod
    def from_dict(raw: dict, where: str, index: int) -> "PointCloudObstacle":
        shape = raw.get("shape", "box")
        if shape not in CLOUD_SHAPES:
            raise ConfigError(f"{where}.shape: unknown {shape!r}; expected one of {list(CLOUD_SHAPES)}")
        name = str(raw.get("name", f"cloud{index}"))
        if shape == "points":
            _unknown(raw, {"name", "shape", "points"}, where)
            try:
                pts = np.array(raw.get("points", []), dtype=np.float64)
            except (TypeError, ValueError):
                raise ConfigError(f"{where}.points: expected a list of [x, y, z]") from None
            if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
                raise ConfigError(f"{where}.points: expected a non-empty list of finite [x, y, z]")
            return PointCloudObstacle(name=name, points=pts, shape=shape)
        _unknown(raw, {"name", "shape", "center", "size", "faces", "count", "seed"}, where)
        center, size = _vec(raw, "center", where), _vec(raw, "size", where)
        if np.any(size < 0):
            raise ConfigError(f"{where}.size: expected non-negative edge lengths, got {list(size)}")
        faces = tuple(raw.get("faces", FACES))
        bad = [f for f in faces if f not in FACES]
        if bad or not faces:
            raise ConfigError(f"{where}.faces: unknown {bad or faces}; expected a subset of {list(FACES)}")
        count = raw.get("count")
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_CLOUD_POINTS:
            raise ConfigError(f"{where}.count: expected a positive integer ≤ {MAX_CLOUD_POINTS}, got {count!r}")
        seed = raw.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{where}.seed: expected a non-negative integer, got {seed!r}")
        pts = PointCloudObstacle.sample_box_surface(center, size, faces, count,
                                                    np.random.default_rng(seed))
        return PointCloudObstacle(name, pts, shape, center, size, faces, seed)


@dataclass(frozen=True)
class Goal:
    """End-effector goal in the base frame.

    position: (3,) m; orientation: (4,) unit quaternion [x, y, z, w] or ``None`` (position only);
    position_tolerance: m; orientation_tolerance: rad (rotation angle of R_goalᵀ R_ee).
    """

    position: np.ndarray
    orientation: np.ndarray | None = None
    position_tolerance: float = 0.01
    orientation_tolerance: float = 0.1

    def rotation(self) -> np.ndarray | None:
        """Rotation matrix (3, 3) of :attr:`orientation`, or None."""
        if self.orientation is None:
            return None
        x, y, z, w = self.orientation
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])

    def errors(self, ee_pose: np.ndarray) -> tuple[float, float]:
        """(position error m, orientation error rad) of an end-effector pose (4, 4); the
        orientation error is 0 for a position-only goal."""
        pos_err = float(np.linalg.norm(ee_pose[:3, 3] - self.position))
        rot = self.rotation()
        if rot is None:
            return pos_err, 0.0
        cos = 0.5 * (np.trace(rot.T @ ee_pose[:3, :3]) - 1.0)
        return pos_err, float(np.arccos(np.clip(cos, -1.0, 1.0)))

    def reached(self, ee_pose: np.ndarray) -> bool:
        pos_err, rot_err = self.errors(ee_pose)
        return pos_err <= self.position_tolerance and rot_err <= self.orientation_tolerance

    @staticmethod
    def from_dict(raw: dict, where: str) -> "Goal":
        _unknown(raw, {"position", "orientation", "position_tolerance", "orientation_tolerance"}, where)
        quat = None
        if "orientation" in raw:
            quat = _vec(raw, "orientation", where, n=4)
            norm = np.linalg.norm(quat)
            if norm < 1e-9:
                raise ConfigError(f"{where}.orientation: expected a unit quaternion [x, y, z, w], got zeros")
            quat = quat / norm
        return Goal(
            position=_vec(raw, "position", where),
            orientation=quat,
            position_tolerance=_num(raw, "position_tolerance", where, default=0.01, lo=0.0, lo_open=True),
            orientation_tolerance=_num(raw, "orientation_tolerance", where, default=0.1, lo=0.0, lo_open=True),
        )


@dataclass(frozen=True)
class Randomization:
    """What :meth:`Scenario.randomized` draws from a seed (see the module docstring)."""

    goal_position: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m half-widths
    sphere_phase: bool = False
    sphere_frequency: float = 0.0  # relative half-width
    start: float = 0.0  # rad half-width

    @staticmethod
    def from_dict(raw: dict, where: str) -> "Randomization":
        _unknown(raw, {"goal_position", "sphere_phase", "sphere_frequency", "start"}, where)
        phase = raw.get("sphere_phase", False)
        if not isinstance(phase, bool):
            raise ConfigError(f"{where}.sphere_phase: expected true or false, got {phase!r}")
        gp = _vec(raw, "goal_position", where, default=[0.0, 0.0, 0.0])
        if np.any(gp < 0):
            raise ConfigError(f"{where}.goal_position: expected non-negative half-widths, got {list(gp)}")
        freq = _num(raw, "sphere_frequency", where, default=0.0, lo=0.0)
        if freq >= 1.0:
            raise ConfigError(f"{where}.sphere_frequency: expected a relative half-width < 1, got {freq}")
        return Randomization(gp, phase, freq, _num(raw, "start", where, default=0.0, lo=0.0))


@dataclass(frozen=True)
class Scenario:
    """One episode's world, start and goal. ``seed`` is the seed it was randomized with."""

    name: str
    start: np.ndarray  # (dof,) rad
    goal: Goal
    duration: float = 10.0  # s
    spheres: tuple[SphereObstacle, ...] = ()
    point_clouds: tuple[PointCloudObstacle, ...] = ()
    randomize: Randomization = field(default_factory=Randomization)
    robot: str = "panda"
    description: str = ""
    seed: int | None = None
    source: str = ""

    @staticmethod
    def from_dict(raw: dict, source: str = "<dict>") -> "Scenario":
        where = f"scenario {source}"
        _unknown(raw, {"name", "description", "robot", "duration", "start", "goal", "spheres",
                       "point_clouds", "randomize"}, where)
        if "goal" not in raw or not isinstance(raw["goal"], dict):
            raise ConfigError(f"{where}: missing table [goal]")
        start = raw.get("start")
        try:
            start = np.array(start, dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.start: expected a list of joint angles (rad), got {start!r}") from None
        if start.ndim != 1 or len(start) == 0 or not np.all(np.isfinite(start)):
            raise ConfigError(f"{where}.start: expected a list of finite joint angles (rad), got {raw.get('start')!r}")
        for key in ("spheres", "point_clouds"):  # (one obstacle message carries at most MAX_SPHERES of each)
            if len(raw.get(key, [])) > MAX_SPHERES:
                raise ConfigError(f"{where}.{key}: {len(raw[key])}, at most {MAX_SPHERES} (what one obstacle message carries)")
        scenario = Scenario(
            name=str(raw.get("name", Path(source).stem)),
            description=str(raw.get("description", "")),
            robot=str(raw.get("robot", "panda")),
            duration=_num(raw, "duration", where, default=10.0, lo=0.0, lo_open=True),
            start=start,
            goal=Goal.from_dict(raw["goal"], f"{where}.goal"),
            spheres=tuple(SphereObstacle.from_dict(s, f"{where}.spheres[{i}]", i)
                          for i, s in enumerate(raw.get("spheres", []))),
            point_clouds=tuple(PointCloudObstacle.from_dict(c, f"{where}.point_clouds[{i}]", i)
                               for i, c in enumerate(raw.get("point_clouds", []))),
            randomize=Randomization.from_dict(raw.get("randomize", {}), f"{where}.randomize"),
            source=source,
        )
        total = sum(len(c.points) for c in scenario.point_clouds)
        if total > MAX_CLOUD_POINTS:
            raise ConfigError(f"{where}.point_clouds: {total} points in all, at most {MAX_CLOUD_POINTS} "
                              "(what one obstacle message carries)")
        return scenario

    @staticmethod
    def from_toml(text: str, source: str = "<toml>") -> "Scenario":
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"scenario {source}: invalid TOML ({exc})") from exc
        return Scenario.from_dict(raw, source)

    @staticmethod
    def from_file(path: str | os.PathLike) -> "Scenario":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"scenario {path}: {exc}") from exc
        return Scenario.from_toml(text, str(path))

    def randomized(self, seed: int | None) -> "Scenario":
        """This scenario with the ``[randomize]`` draws of ``seed`` applied (``None``: as is).

        Draw order (fixed, so a seed means the same episode everywhere): goal offset (3),
        sphere phases (S), sphere frequency factors (S), start offsets (dof).
        """
        if seed is None:
            return dataclasses.replace(self, seed=None)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"seed: expected a non-negative integer or None, got {seed!r}")
        rng = np.random.default_rng(int(seed))
        rz = self.randomize
        goal_offset = rng.uniform(-1.0, 1.0, 3) * rz.goal_position
        phases = rng.uniform(0.0, 2.0 * np.pi, len(self.spheres))
        freqs = rng.uniform(1.0 - rz.sphere_frequency, 1.0 + rz.sphere_frequency, len(self.spheres))
        start_offset = rng.uniform(-1.0, 1.0, len(self.start)) * rz.start
        spheres = tuple(
            dataclasses.replace(
                s,
                phase=float(phases[i]) if rz.sphere_phase else s.phase,
                frequency=s.frequency * float(freqs[i]),
            )
            for i, s in enumerate(self.spheres)
        )
        goal = dataclasses.replace(self.goal, position=self.goal.position + goal_offset)
        return dataclasses.replace(self, goal=goal, spheres=spheres, start=self.start + start_offset,
                                   seed=int(seed))


def scenario_dirs() -> list[Path]:
    """Where scenario names are looked up: ``$IDF_SCENARIOS`` (``os.pathsep``-separated), then
    the scenarios shipped with the simulator service (``services/sim/scenarios``)."""
    dirs = [Path(p) for p in os.environ.get("IDF_SCENARIOS", "").split(os.pathsep) if p]
    spec = importlib.util.find_spec("services.sim")
    if spec is not None and spec.submodule_search_locations:
        dirs += [Path(p) / "scenarios" for p in spec.submodule_search_locations]
    return dirs


def available_scenarios() -> list[str]:
    """Names of the scenario files found in :func:`scenario_dirs`."""
    return sorted({p.stem for d in scenario_dirs() if d.is_dir() for p in d.glob("*.toml")})


def load_scenario(name: str | os.PathLike) -> Scenario:
    """Load a scenario by name (``fig2``) or by path to a ``.toml`` file."""
    path = Path(name)
    if path.suffix == ".toml" and path.exists():
        return Scenario.from_file(path)
    for d in scenario_dirs():
        cand = d / f"{name}.toml"
        if cand.exists():
            return Scenario.from_file(cand)
    raise ConfigError(f"scenario {str(name)!r}: unknown; expected one of {available_scenarios()} "
                      f"or a path to a .toml file")
