"""Robot description: a data-driven loader (URDF + joint names + link groups from a TOML file).

Frames: every pose is in the robot's base frame (the URDF root, ``panda_link0`` for the Panda).
Units: metres, radians, seconds.

A :class:`Robot` owns pinocchio ``Model``/``Data`` and a collision ``GeometryModel`` reduced to
the configured joints (the other joints are locked at the configured positions). ``Data`` objects
are not thread safe: use one :class:`Robot` per thread or process (``Robot.copy()``).
"""

from __future__ import annotations

import itertools
import os
import sys
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin

from idf import validate
from idf.errors import ConfigError

ROBOTS_DIR = Path(__file__).parent / "robots"


def share_dir() -> Path:
    """Folder that holds ``example-robot-data/`` (the cmeel prefix share folder of the wheel).

    ``$IDF_ROBOT_SHARE`` overrides it (a machine that carries only the Panda description).
    """
    env = os.environ.get("IDF_ROBOT_SHARE")
    if env:
        return Path(env)
    for base in sys.path:
        cand = Path(base) / "cmeel.prefix" / "share"
        if (cand / "example-robot-data").is_dir():
            return cand
    raise ConfigError(
        "cannot find example-robot-data's share folder (cmeel.prefix/share) on sys.path; "
        "install example-robot-data or set IDF_ROBOT_SHARE"
    )


@dataclass(frozen=True)
class RobotConfig:
    """What a robot file says. See ``idf/robots/panda.toml`` for the documented example."""

    name: str
    urdf: str
    joints: tuple[str, ...]
    links: dict[str, tuple[str, ...]]
    ee_frame: str
    locked_joints: dict[str, float] = field(default_factory=dict)
    acceleration_limits: tuple[float, ...] | None = None
    srdf: str | None = None  # share-relative SRDF whose <disable_collisions> prune the self-collision pairs

    @staticmethod
    def from_file(path: str | os.PathLike) -> "RobotConfig":
        path = Path(path)
        try:
            raw = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"robot config {path}: {exc}") from exc
        missing = {"name", "urdf", "joints", "links", "ee_frame"} - raw.keys()
        if missing:
            raise ConfigError(f"robot config {path}: missing keys {sorted(missing)}")
        acc = raw.get("acceleration_limits")
        if acc is not None and len(acc) != len(raw["joints"]):
            raise ConfigError(
                f"robot config {path}: acceleration_limits has {len(acc)} entries, "
                f"expected {len(raw['joints'])} (one per joint)"
            )
        return RobotConfig(
            name=str(raw["name"]),
            urdf=str(raw["urdf"]),
            joints=tuple(raw["joints"]),
            links={k: tuple(v) for k, v in raw["links"].items()},
            ee_frame=str(raw["ee_frame"]),
            locked_joints={k: float(v) for k, v in raw.get("locked_joints", {}).items()},
            acceleration_limits=None if acc is None else tuple(float(a) for a in acc),
            srdf=None if raw.get("srdf") is None else str(raw["srdf"]),
        )

    @staticmethod
    def named(name: str) -> "RobotConfig":
        """Config of a robot shipped in ``idf/robots`` (e.g. ``"panda"``) or a path to a file."""
        path = Path(name)
        if path.suffix == ".toml" and path.exists():
            return RobotConfig.from_file(path)
        path = ROBOTS_DIR / f"{name}.toml"
        if not path.exists():
            known = sorted(p.stem for p in ROBOTS_DIR.glob("*.toml"))
            raise ConfigError(f"robot {name!r}: unknown; expected one of {known} or a .toml path")
        return RobotConfig.from_file(path)


class Robot:
    """A loaded robot: kinematics (pinocchio) and per-link collision geometry (coal).

    Attributes:
        joint_names: names of the ``dof`` joints of ``q`` (rad).
        lower, upper: joint position limits (rad), shape (dof,).
        velocity_limits: (rad/s), shape (dof,).
        acceleration_limits: (rad/s^2), shape (dof,), or ``None`` when unknown.
        link_names: the K links of the distance function, in output order.
        link_geometry_ids: for each link, the ids of its objects in ``geom_model``.
        self_collision_pairs: pairs ``(a, b)`` of ``geom_model`` ids that may touch each other
            (see :meth:`_self_collision_pairs`).
    """

    def __init__(self, config: RobotConfig):
        self.config = config
        share = share_dir()
        urdf = share / config.urdf
        if not urdf.exists():
            raise ConfigError(f"robot {config.name!r}: URDF not found at {urdf}")
        full = pin.buildModelFromUrdf(str(urdf))
        geom = pin.buildGeomFromUrdf(full, str(urdf), pin.GeometryType.COLLISION, package_dirs=[str(share)])
        names = list(full.names)
        for j in config.joints:
            if j not in names:
                raise ConfigError(f"robot {config.name!r}: joint {j!r} not in URDF joints {names[1:]}")
        q_ref = pin.neutral(full)
        lock_ids = []
        for jname in names[1:]:
            if jname in config.joints:
                continue
            jid = full.getJointId(jname)
            if jname not in config.locked_joints:
                raise ConfigError(
                    f"robot {config.name!r}: joint {jname!r} is neither in 'joints' nor in "
                    f"'locked_joints'"
                )
            q_ref[full.joints[jid].idx_q] = config.locked_joints[jname]
            lock_ids.append(jid)
        self.model, self.geom_model = pin.buildReducedModel(full, geom, lock_ids, q_ref)
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.geom_model)
        if self.model.nq != len(config.joints):
            raise ConfigError(
                f"robot {config.name!r}: reduced model has nq={self.model.nq}, "
                f"expected {len(config.joints)} revolute joints"
            )
        model_order = tuple(self.model.names[1:])
        if model_order != tuple(config.joints):
            raise ConfigError(
                f"robot {config.name!r}: 'joints' must list the joints in the URDF's kinematic order "
                f"(the order of q), expected {list(model_order)}, got {list(config.joints)}"
            )
        self.dof = self.model.nq
        self.joint_names = tuple(config.joints)
        self.lower = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        self.upper = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self.velocity_limits = np.array(self.model.velocityLimit, dtype=np.float64)
        self.effort_limits = np.array(self.model.effortLimit, dtype=np.float64)
        self.acceleration_limits = (
            None if config.acceleration_limits is None else np.array(config.acceleration_limits)
        )
        self.link_names = tuple(config.links.keys())
        frame_of = {self.model.frames[g.parentFrame].name: [] for g in self.geom_model.geometryObjects}
        for gid, g in enumerate(self.geom_model.geometryObjects):
            frame_of[self.model.frames[g.parentFrame].name].append(gid)
        ids = []
        for link, urdf_links in config.links.items():
            group = []
            for ul in urdf_links:
                if ul not in frame_of:
                    raise ConfigError(
                        f"robot {config.name!r}: link group {link!r} names URDF link {ul!r}, which "
                        f"has no collision geometry; links with geometry: {sorted(frame_of)}"
                    )
                group.extend(frame_of[ul])
            ids.append(tuple(group))
        self.link_geometry_ids = tuple(ids)
        self.geometry_link = {gid: k for k, group in enumerate(ids) for gid in group}  # object → link index
        self.self_collision_pairs = self._self_collision_pairs(share)
        if not self.model.existFrame(config.ee_frame):
            raise ConfigError(f"robot {config.name!r}: ee_frame {config.ee_frame!r} not in the URDF")
        self.ee_frame_id = self.model.getFrameId(config.ee_frame)

    def _self_collision_pairs(self, share: Path) -> tuple[tuple[int, int], ...]:
        """Pairs of collision objects (ids, a < b) of the distance function's links that can
        touch: on different URDF links moved by different joints (objects on one rigid body, or
        on bodies welded by a locked joint, keep their distance), minus the link pairs the SRDF
        disables (``<disable_collisions>``: adjacent links, and pairs its generator never saw
        in contact within the joint limits) — the convention of MoveIt's collision matrix."""
        disabled: set[frozenset[str]] = set()
        if self.config.srdf is not None:
            path = share / self.config.srdf
            try:
                root = ET.parse(path).getroot()
            except (OSError, ET.ParseError) as exc:
                raise ConfigError(f"robot {self.config.name!r}: cannot read SRDF {path}: {exc}") from exc
            disabled = {frozenset((e.get("link1"), e.get("link2"))) for e in root.iter("disable_collisions")}
        objects = self.geom_model.geometryObjects
        frame = {gid: self.model.frames[objects[gid].parentFrame].name for gid in self.geometry_link}
        return tuple(
            (a, b) for a, b in itertools.combinations(sorted(self.geometry_link), 2)
            if frame[a] != frame[b] and objects[a].parentJoint != objects[b].parentJoint
            and frozenset((frame[a], frame[b])) not in disabled
        )

    @property
    def name(self) -> str:
        return self.config.name

    @property
    def num_links(self) -> int:
        return len(self.link_names)

    def copy(self) -> "Robot":
        """An independent instance (own pinocchio Data) for another thread."""
        return Robot(self.config)

    # ----------------------------------------------------------------------------- validation
    def check_q(self, q: object, name: str = "q", limits: bool = True) -> np.ndarray:
        """Validate configurations ``q`` of shape (dof,) or (N, dof); return float64 array.

        With ``limits`` (default), values outside the URDF joint limits raise
        :class:`~idf.errors.ValidationError`.
        """
        arr = np.asarray(q) if not isinstance(q, np.ndarray) else q
        shape = (self.dof,) if np.ndim(arr) == 1 else (None, self.dof)
        arr = validate.array(arr, name, shape)
        if limits:
            validate.within_limits(arr, self.lower, self.upper, name)
        return arr

    def _one_q(self, q: object, name: str = "q") -> np.ndarray:
        """One configuration (dof,) rad, not checked against the limits (kinematics is defined
        everywhere)."""
        return validate.array(q, name, (self.dof,))

    # ----------------------------------------------------------------------------- kinematics
    def _update(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def geometry_placements(self, q: object) -> list[pin.SE3]:
        """World (base-frame) placement of every collision object of ``geom_model`` at ``q``."""
        q = self._one_q(q)
        self._update(q)
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, self.geom_data)
        return [pin.SE3(p) for p in self.geom_data.oMg]

    def frame_pose(self, q: object, frame: str) -> np.ndarray:
        """Homogeneous transform (4, 4) of URDF frame ``frame`` in the base frame at ``q``."""
        q = self._one_q(q)
        if not self.model.existFrame(frame):
            raise ConfigError(f"frame {frame!r} not in robot {self.name!r}")
        self._update(q)
        return self.data.oMf[self.model.getFrameId(frame)].homogeneous.copy()

    def ee_pose(self, q: object) -> np.ndarray:
        """End-effector (``ee_frame``) pose (4, 4) in the base frame."""
        q = self._one_q(q)
        self._update(q)
        return self.data.oMf[self.ee_frame_id].homogeneous.copy()

    def ee_jacobian(self, q: object) -> np.ndarray:
        """Jacobian (6, dof) of the end-effector: rows [v_x, v_y, v_z, w_x, w_y, w_z] expressed in
        the base frame at the end-effector origin (pinocchio LOCAL_WORLD_ALIGNED)."""
        q = self._one_q(q)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameJacobian(
            self.model, self.data, self.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()

    def random_configurations(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` configurations uniform within the joint limits, shape (n, dof), rad."""
        return rng.uniform(self.lower, self.upper, size=(n, self.dof))


@lru_cache(maxsize=8)
def _cached(name: str) -> Robot:
    return Robot(RobotConfig.named(name))


def load_robot(name: str = "panda", shared: bool = False) -> Robot:
    """Load a robot by name (``idf/robots/<name>.toml``) or config path.

    ``shared=True`` returns a per-process cached instance (cheap; not for concurrent threads).
    """
    if shared:
        return _cached(name)
    return Robot(RobotConfig.named(name))
