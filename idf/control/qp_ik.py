"""Reactive collision-avoiding inverse kinematics as one QP per control tick (paper, eq. (2)).

    min_{Δq, δ}  δᵀ Q δ + Δqᵀ R Δq
    s.t.  J(q) Δq − δ = e                                   (end-effector task, base frame)
          q⁻ + m_q ≤ q + Δq ≤ q⁺ − m_q,  |Δq| ≤ v_max·dt     (joint limits and speeds)
          −∂Γ_k(q, y_s)/∂q · Δq ≤ Γ_k(q, y_s) − r_s − m      (each link k, obstacle s)

Scaling: the QP is posed in rates, x = [v, δ̇, σ] with v = Δq/dt (rad/s), δ̇ = δ/dt and the
collision slacks σ (m/s). Dividing eq. (2)'s cost by dt² and its constraints by dt leaves the
minimiser unchanged and keeps Clarabel's absolute tolerances meaningful (a 5 ms step has costs
around 1e-6 in Δq units). So the task row reads J v − δ̇ = ẋ_task, and a collision row
−∂Γ/∂q · v − σ ≤ γ (Γ − r − m) − v_obs: the clearance may shrink at most at rate γ·(gap), a
velocity damper. ``collision_gain`` γ = 1/dt is eq. (2) verbatim (the whole gap may close in one
step); smaller γ approaches obstacles exponentially. v_obs is an obstacle's speed bound: Γ is
1-Lipschitz in y, so an obstacle moving at speed ‖ẏ‖ shrinks Γ by at most ‖ẏ‖ per second.

Infeasibility: with ``collision_mode="soft"`` (default) every collision row has a slack σ ≥ 0
priced with an exact L1 penalty (plus a small quadratic), so the QP is always feasible and equals
the hard QP whenever that one is feasible and the penalty exceeds its multipliers; a positive σ
(``QpIkResult.collision_violation``) means the robot is already inside the margin or cannot get
out fast enough, and it moves away as fast as the limits allow. With ``"hard"`` an infeasible
problem returns ``ok=False`` and a zero command, for a caller that prefers to safe-stop.

Frames and units: base frame, m, rad, s. Everything here is pure numpy + Clarabel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from functools import cached_property, lru_cache

import clarabel
import numpy as np
from scipy import sparse

from idf import validate
from idf.control.provider import MinDistances
from idf.control.tasks import PoseGoal, pose_error, task_step
from idf.errors import ConfigError, ValidationError
from idf.robot import Robot

__all__ = [
    "CollisionPairs",
    "QpIkConfig",
    "QpIkResult",
    "QpProblem",
    "QpWorkspace",
    "build_qp",
    "solve_qp_ik",
]

COLLISION_MODES = ("soft", "hard")
_OK = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)


@dataclass(frozen=True)
class QpIkConfig:
    """Weights, gains and limits of the QP. Validated at construction."""

    dt: float = 0.005  # [s] control period; Δq = v·dt
    position_weight: float = 1.0  # Q, [cost] / [m]² of position slack
    orientation_weight: float = 0.1  # Q, [cost] / [rad]² of orientation slack; 0: position only
    damping: float = 1e-3  # R, [cost] / [rad]² (damped least squares λ² = R/Q)
    posture_weight: float = 0.0  # [cost] / [rad]²: null-space pull towards a posture
    posture_gain: float = 1.0  # [1/s]
    position_gain: float = 10.0  # [1/s] proportional gain of the position task
    orientation_gain: float = 10.0  # [1/s]
    max_linear_speed: float = 0.5  # [m/s] of the end-effector task
    max_angular_speed: float = 2.0  # [rad/s]
    velocity_fraction: float = 0.5  # of the robot's joint velocity limits, in (0, 1]
    acceleration_fraction: float | None = 1.0  # of its acceleration limits; None: not used
    joint_margin: float = 0.05  # [rad] kept from every joint limit
    collision_margin: float = 0.02  # [m] m in eq. (2): the clearance kept from every obstacle
    influence_distance: float = 0.20  # [m] only pairs with Γ − r below this get a constraint
    collision_gain: float = 20.0  # [1/s] γ; ≥ 1/dt is eq. (2) verbatim
    collision_mode: str = "soft"  # "soft" (penalised slack) or "hard" (may be infeasible)
    slack_linear_weight: float = 1e3  # [cost] / [m/s] exact-penalty weight of σ
    slack_quadratic_weight: float = 1e4  # [cost] / [m/s]²
    max_iterations: int = 50
    tolerance: float = 1e-8  # Clarabel's gap and feasibility tolerances

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "collision_mode":
                if v not in COLLISION_MODES:
                    raise ConfigError(f"collision_mode: {v!r} unknown; expected one of {COLLISION_MODES}")
                continue
            if v is None and f.name == "acceleration_fraction":
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
                raise ConfigError(f"{f.name}: expected a finite number, got {v!r}")
        positive = ("dt", "position_weight", "damping", "position_gain", "orientation_gain",
                    "max_linear_speed", "max_angular_speed", "collision_gain", "slack_linear_weight")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        for name in ("orientation_weight", "posture_weight", "posture_gain", "joint_margin",
                     "collision_margin", "slack_quadratic_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name}: expected ≥ 0, got {getattr(self, name)!r}")
        if not (self.max_iterations >= 1 and float(self.max_iterations).is_integer()):  # Clarabel's max_iter
            raise ConfigError(f"max_iterations: expected a whole number ≥ 1, got {self.max_iterations!r}")
        if not 0.0 < self.tolerance < 1.0:  # gap and feasibility: 1 would accept any point
            raise ConfigError(f"tolerance: expected a tolerance in (0, 1), got {self.tolerance!r}")
        for name in ("velocity_fraction", "acceleration_fraction"):
            v = getattr(self, name)
            if v is not None and not 0.0 < v <= 1.0:
                raise ConfigError(f"{name}: expected a fraction in (0, 1], got {v!r}")
        if self.influence_distance <= self.collision_margin:
            raise ConfigError(
                f"influence_distance: {self.influence_distance!r} m must exceed collision_margin "
                f"{self.collision_margin!r} m, or constraints would switch on only inside the margin"
            )

    def check_robot(self, robot: Robot) -> None:
        """Raise ConfigError unless ``joint_margin`` leaves every joint of ``robot`` a non-empty
        range: 2·margin < upper − lower (else the position box lower + m ≤ q ≤ upper − m is
        inverted). Checked where a config meets its robot (:func:`build_qp`, the controllers)."""
        width = robot.upper - robot.lower
        j = int(np.argmin(width))
        if not 2.0 * self.joint_margin < width[j]:
            raise ConfigError(
                f"joint_margin: {self.joint_margin:g} rad leaves joint {j} of robot {robot.name!r} no range "
                f"(limits [{robot.lower[j]:.6g}, {robot.upper[j]:.6g}] rad); expected a margin "
                f"< {width[j] / 2:g} rad, half its narrowest joint range"
            )


SELF = -2  # CollisionPairs.obstacles of a pair of the robot's own links


@dataclass(frozen=True)
class CollisionPairs:
    """M (link, obstacle) pairs: clearance Γ_k(q, y_s) − r_s and its gradient, at the current q.

    distances: (M,) m. gradients: (M, dof) ∂Γ/∂q, m/rad. links: (M,) link index k.
    obstacles: (M,) obstacle (point) index s, −1 when unknown, ``SELF`` (−2) for a pair of the
    robot's own links (:func:`CollisionPairs.from_self`; ``links`` is then the pair's second link).
    speeds: (M,) m/s, a bound on how fast obstacle s moves (0: static).
    """

    distances: np.ndarray
    gradients: np.ndarray
    links: np.ndarray | None = None
    obstacles: np.ndarray | None = None
    speeds: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = validate.array(self.distances, "distances", (None,))
        m = len(d)
        g = validate.array(self.gradients, "gradients", (m, None))
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        set_("distances", d)
        set_("gradients", g)
        links = np.arange(m) if self.links is None else self.links
        set_("links", validate.array(links, "links", (m,), np.int64))
        obs = np.full(m, -1) if self.obstacles is None else self.obstacles
        set_("obstacles", validate.array(obs, "obstacles", (m,), np.int64))
        sp = validate.array(np.zeros(m) if self.speeds is None else self.speeds, "speeds", (m,))
        if np.any(sp < 0):
            raise ValidationError(f"speeds: expected obstacle speeds ≥ 0 m/s, got min {sp.min():.6g}")
        set_("speeds", sp)

    def __len__(self) -> int:
        return len(self.distances)

    @staticmethod
    def from_min_distances(
        md: MinDistances, obstacle_speeds: np.ndarray | None = None, row: int = 0
    ) -> "CollisionPairs":
        """Per link, the closest obstacle point (``min`` mode) of configuration ``row``.

        ``obstacle_speeds`` (P,) m/s per queried point; the arg-min picks each link's entry.
        """
        if md.gradients is None:
            raise ValidationError("min_distances: gradients are required for QP constraints, got None")
        arg = np.asarray(md.argmin[row], dtype=np.int64)
        speeds = None
        if obstacle_speeds is not None:
            sp = validate.array(obstacle_speeds, "obstacle_speeds", (None,))
            if arg.size and arg.max() >= len(sp):
                raise ValidationError(
                    f"obstacle_speeds: has {len(sp)} entries, but arg-min index {arg.max()} was returned"
                )
            speeds = sp[arg]
        k = md.distances.shape[1]
        return CollisionPairs(md.distances[row], md.gradients[row], np.arange(k), arg, speeds)

    @staticmethod
    def from_grid(
        distances: np.ndarray, gradients: np.ndarray, obstacle_speeds: np.ndarray | None = None
    ) -> "CollisionPairs":
        """Every (obstacle s, link k) pair: ``distances`` (S, K) m, ``gradients`` (S, K, dof)."""
        d = validate.array(distances, "distances", (None, None))
        s, k = d.shape
        g = validate.array(gradients, "gradients", (s, k, None))
        sp = None if obstacle_speeds is None else np.repeat(
            validate.array(obstacle_speeds, "obstacle_speeds", (s,)), k)
        return CollisionPairs(d.reshape(-1), g.reshape(s * k, -1), np.tile(np.arange(k), s),
                              np.repeat(np.arange(s), k), sp)

    @staticmethod
    def from_self(pairs) -> "CollisionPairs":
        """Self-collision pairs (:meth:`idf.self_collision.SelfCollisionCheck.within`): distance
        between two links and its gradient; the same velocity-damper row as an obstacle's."""
        m = len(pairs.distances)
        return CollisionPairs(pairs.distances, pairs.gradients, np.asarray(pairs.links).reshape(m, 2)[:, 1],
                              np.full(m, SELF), np.zeros(m))

    @staticmethod
    def concat(*parts: "CollisionPairs | None") -> "CollisionPairs | None":
        """The pairs of every part in order (None parts skipped; None if there are none)."""
        parts = tuple(p for p in parts if p is not None)
        if len(parts) <= 1:
            return parts[0] if parts else None
        return CollisionPairs(*(np.concatenate([getattr(p, name) for p in parts])
                                for name in ("distances", "gradients", "links", "obstacles", "speeds")))

    def subset(self, index: np.ndarray) -> "CollisionPairs":
        """The pairs at ``index`` (already validated: no checks repeated)."""
        out = object.__new__(CollisionPairs)
        for name in ("distances", "gradients", "links", "obstacles", "speeds"):
            object.__setattr__(out, name, getattr(self, name)[index])
        return out


@dataclass(frozen=True)
class QpProblem:
    """The QP of one tick in Clarabel's form: min ½xᵀPx + cᵀx s.t. Ax + s = b, s ∈ cones.

    x = [v (n, rad/s), δ̇ (t, m/s | rad/s), σ (M if soft, m/s)]; rows = [task (t, zero cone),
    upper joint bounds (n), lower joint bounds (n), collisions (M), σ ≥ 0 (M if soft)].
    """

    p_diag: np.ndarray  # (nx,) P is diagonal
    c: np.ndarray
    a_data: np.ndarray  # CSC values of A; pattern from a_indices / a_indptr
    a_indices: np.ndarray
    a_indptr: np.ndarray
    b: np.ndarray
    n_joints: int
    n_task: int
    n_collision: int
    soft: bool
    lower: np.ndarray  # (n,) rad/s, the joint-rate box actually imposed
    upper: np.ndarray
    task_velocity: np.ndarray  # (t,) the asked end-effector rate ẋ_task = e/dt
    collisions: CollisionPairs  # the active (constrained) subset of the input pairs
    active_index: np.ndarray  # (M,) indices of those pairs in the input
    dt: float

    @cached_property
    def P(self) -> sparse.csc_matrix:
        """(nx, nx) upper triangle of P, CSC."""
        nx = len(self.p_diag)
        return sparse.csc_matrix((self.p_diag, np.arange(nx), np.arange(nx + 1)), shape=(nx, nx))

    @cached_property
    def A(self) -> sparse.csc_matrix:
        """(rows, nx) constraint matrix, CSC, every block entry structural (explicit zeros kept)."""
        return sparse.csc_matrix((self.a_data, self.a_indices, self.a_indptr),
                                 shape=(len(self.b), len(self.p_diag)))

    @property
    def cones(self) -> list:
        return [clarabel.ZeroConeT(self.n_task), clarabel.NonnegativeConeT(len(self.b) - self.n_task)]

    @property
    def collision_rows(self) -> slice:
        start = self.n_task + 2 * self.n_joints
        return slice(start, start + self.n_collision)

    def violation(self, x: np.ndarray) -> float:
        """Largest constraint violation of a candidate ``x`` (in the rows' units)."""
        r = self.A @ x - self.b
        eq = np.abs(r[: self.n_task]).max(initial=0.0)
        return float(max(eq, r[self.n_task:].max(initial=0.0)))


@dataclass
class QpIkResult:
    """One tick's answer. ``velocity`` is the joint command (rad/s), ``dq`` = velocity·dt (rad).

    ``ok`` is False when the solver failed or a hard problem was infeasible; ``velocity`` is then
    zero and the caller should safe-stop. ``collision_violation`` (m/s) > 0 means a soft collision
    row was relaxed. Active sets index the input pairs / joints.
    """

    velocity: np.ndarray
    dq: np.ndarray
    ok: bool
    status: str
    iterations: int
    solve_time_s: float  # Clarabel's own solve time
    build_time_s: float  # FK, Jacobian and matrix assembly
    objective: float
    task_slack: np.ndarray  # δ̇ (t,): the part of the task rate not achieved
    collision_violation: float
    active_collisions: np.ndarray
    active_joint_bounds: np.ndarray  # joints at their rate box (speed, acceleration or position)
    num_constraints: int
    problem: QpProblem = field(repr=False)

    def summary(self) -> dict:
        """JSON-friendly solver info."""
        return {
            "ok": self.ok, "status": self.status, "iterations": self.iterations,
            "solve_time_s": self.solve_time_s, "build_time_s": self.build_time_s,
            "collision_constraints": self.problem.n_collision,
            "active_collisions": self.active_collisions.tolist(),
            "active_joint_bounds": self.active_joint_bounds.tolist(),
            "collision_violation": self.collision_violation,
        }


class QpWorkspace:
    """Keeps one Clarabel solver between ticks and updates its data in place while the problem
    size is unchanged, skipping setup (allocation, symbolic factorisation). Clarabel is an
    interior-point method: it does not warm-start from the previous iterate, so iteration counts
    do not change; the saving is the setup. Not thread safe: one per control loop."""

    def __init__(self) -> None:
        self._solver = None
        self._key: tuple | None = None
        self.rebuilds = 0

    def solve(self, problem: QpProblem, config: QpIkConfig):
        """Clarabel's solution of ``problem``; the solver is rebuilt only when the problem's
        shape (rows, variables) or ``config`` changed."""
        key = (problem.n_joints, problem.n_task, problem.n_collision, problem.soft, config)
        if self._solver is not None and key == self._key:
            self._solver.update(P=problem.p_diag, q=problem.c, A=problem.a_data, b=problem.b)
        else:
            self._solver = clarabel.DefaultSolver(
                problem.P, problem.c, problem.A, problem.b, problem.cones, _settings(config))
            self._key = key
            self.rebuilds += 1
        return self._solver.solve()


@lru_cache(maxsize=64)
def _a_pattern(n: int, t: int, m: int, soft: bool) -> tuple[np.ndarray, np.ndarray]:
    """CSC row indices and column pointers of A (dense J and gradient blocks, kept structural
    so values can be updated in place)."""
    coll0 = t + 2 * n
    rows = [np.concatenate([np.arange(t), [t + j, t + n + j], coll0 + np.arange(m)]) for j in range(n)]
    rows += [np.array([i]) for i in range(t)]
    if soft:
        rows += [np.array([coll0 + i, coll0 + m + i]) for i in range(m)]
    indptr = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
    return np.concatenate(rows).astype(np.int64), indptr


def _joint_rate_bounds(robot: Robot, q: np.ndarray, dq: np.ndarray | None, cfg: QpIkConfig):
    """Box on v (rad/s): speed limits ∩ reachable by acceleration from ``dq`` ∩ position limits
    with margin (including a braking bound: v for this period, then braking at a, stops within
    the room r = q⁺ − q: v dt + v² / (2a) ≤ r, v ≤ −a dt + √(a² dt² + 2 a r)). Always non-empty: position
    bounds are clipped into the speed/acceleration box, so a robot outside its margin is pushed
    back as fast as allowed rather than made infeasible."""
    vmax = cfg.velocity_fraction * robot.velocity_limits
    lo, hi = -vmax, vmax.copy()
    amax = None
    if cfg.acceleration_fraction is not None and robot.acceleration_limits is not None:
        amax = cfg.acceleration_fraction * robot.acceleration_limits
        if dq is not None:
            alo, ahi = dq - amax * cfg.dt, dq + amax * cfg.dt
            lo2, hi2 = np.maximum(lo, alo), np.minimum(hi, ahi)
            empty = lo2 > hi2  # moving faster than the speed box: brake as hard as allowed
            lo2[empty] = np.where(ahi[empty] < lo[empty], ahi[empty], alo[empty])
            hi2[empty] = lo2[empty]
            lo, hi = lo2, hi2
    room_hi = (robot.upper - cfg.joint_margin) - q
    room_lo = q - (robot.lower + cfg.joint_margin)
    p_hi, p_lo = room_hi / cfg.dt, -room_lo / cfg.dt
    if amax is not None:
        ad = amax * cfg.dt
        p_hi = np.minimum(p_hi, -ad + np.sqrt(ad * ad + 2.0 * amax * np.maximum(room_hi, 0.0)))
        p_lo = np.maximum(p_lo, ad - np.sqrt(ad * ad + 2.0 * amax * np.maximum(room_lo, 0.0)))
    p_lo = np.minimum(p_lo, p_hi)
    return np.clip(p_lo, lo, hi), np.clip(p_hi, lo, hi)


def build_qp(
    robot: Robot,
    q: object,
    goal: PoseGoal | np.ndarray,
    config: QpIkConfig = QpIkConfig(),
    collisions: CollisionPairs | None = None,
    dq: object | None = None,
    q_posture: object | None = None,
) -> QpProblem:
    """Assemble the QP of eq. (2) at configuration ``q`` (rad) without solving it.

    goal: :class:`PoseGoal`, position (3,) m or pose (4, 4), base frame, for ``robot``'s ee frame.
    collisions: the (link, obstacle) clearances at ``q``; pairs at or beyond
    ``influence_distance`` get no row. dq: measured joint velocity (rad/s), enables the
    acceleration box. q_posture: target of the posture term (default: the middle of the limits).
    """
    cfg = config
    cfg.check_robot(robot)
    q = robot.check_q(q, limits=False)
    n = robot.dof
    dq = None if dq is None else validate.array(dq, "dq", (n,))
    goal = PoseGoal.parse(goal)
    err = pose_error(robot.ee_pose(q), goal, orientation=cfg.orientation_weight > 0.0)
    jac = robot.ee_jacobian(q)[: len(err)]
    xdot = task_step(err, cfg.dt, cfg.position_gain, cfg.orientation_gain,
                     cfg.max_linear_speed, cfg.max_angular_speed) / cfg.dt
    t = len(err)

    if collisions is None:
        collisions = CollisionPairs(np.zeros(0), np.zeros((0, n)))
    if not isinstance(collisions, CollisionPairs):
        raise ValidationError(f"collisions: expected CollisionPairs or None, got {type(collisions).__name__}")
    if collisions.gradients.shape[1] != n:
        raise ValidationError(
            f"collisions.gradients: expected (M, {n}) for robot {robot.name!r}, "
            f"got {collisions.gradients.shape}")
    keep = np.flatnonzero(collisions.distances < cfg.influence_distance)
    pairs = collisions.subset(keep)
    m = len(pairs)
    soft = cfg.collision_mode == "soft"

    lo, hi = _joint_rate_bounds(robot, q, dq, cfg)
    gain = min(cfg.collision_gain, 1.0 / cfg.dt)
    rhs = gain * (pairs.distances - cfg.collision_margin) - pairs.speeds

    nx = n + t + (m if soft else 0)
    w_task = np.full(t, cfg.position_weight)
    w_task[3:] = cfg.orientation_weight
    p_diag = np.concatenate([np.full(n, cfg.damping + cfg.posture_weight), w_task,
                             np.full(m if soft else 0, cfg.slack_quadratic_weight)]) * 2.0
    c = np.zeros(nx)
    if cfg.posture_weight > 0.0:
        target = (robot.lower + robot.upper) / 2 if q_posture is None else robot.check_q(q_posture, "q_posture")
        c[:n] = -2.0 * cfg.posture_weight * cfg.posture_gain * (target - q)
    if soft:
        c[n + t:] = cfg.slack_linear_weight

    joint_cols = np.concatenate([jac.T, np.ones((n, 1)), -np.ones((n, 1)), -pairs.gradients.T], axis=1)
    data = [joint_cols.reshape(-1), -np.ones(t)]
    if soft:
        data.append(-np.ones(2 * m))
    indices, indptr = _a_pattern(n, t, m, soft)
    b = np.concatenate([xdot, hi, -lo, rhs, np.zeros(m if soft else 0)])
    return QpProblem(p_diag, c, np.concatenate(data), indices, indptr, b, n, t, m, soft, lo, hi,
                     xdot, pairs, keep, cfg.dt)


def _settings(cfg: QpIkConfig) -> clarabel.DefaultSettings:
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.presolve_enable = False  # keeps in-place data updates possible
    s.input_sparse_dropzeros = False
    s.max_iter = int(cfg.max_iterations)
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = cfg.tolerance
    s.max_threads = 1
    return s


def solve_qp_ik(
    robot: Robot,
    q: object,
    goal: PoseGoal | np.ndarray,
    config: QpIkConfig = QpIkConfig(),
    collisions: CollisionPairs | None = None,
    dq: object | None = None,
    q_posture: object | None = None,
    workspace: QpWorkspace | None = None,
) -> QpIkResult:
    """Solve one tick of eq. (2); see :func:`build_qp` for the arguments.

    Returns the joint velocity command (rad/s) and Δq over ``config.dt``. Pass the same
    :class:`QpWorkspace` every tick to reuse the solver's setup.
    """
    t0 = time.perf_counter()
    prob = build_qp(robot, q, goal, config, collisions, dq, q_posture)
    build_s = time.perf_counter() - t0
    sol = (workspace or QpWorkspace()).solve(prob, config)
    n, t, m = prob.n_joints, prob.n_task, prob.n_collision
    ok = sol.status in _OK
    x = np.asarray(sol.x) if ok else np.zeros(len(prob.p_diag))
    s = np.asarray(sol.s) if ok else np.full(len(prob.b), np.inf)
    # the box is hard: remove the solver's last ~tolerance of overshoot
    v = np.clip(x[:n], prob.lower, prob.upper) if ok else np.zeros(n)
    active_tol = 1e-6 * (1.0 + np.abs(prob.b))
    rows = prob.collision_rows
    act_c = prob.active_index[s[rows] <= active_tol[rows]]
    ub = s[t: t + n] <= active_tol[t: t + n]
    lb = s[t + n: t + 2 * n] <= active_tol[t + n: t + 2 * n]
    act_j = np.flatnonzero(ub | lb)
    viol = float(x[n + t:].max(initial=0.0)) if prob.soft and ok else 0.0
    return QpIkResult(
        velocity=v, dq=v * config.dt, ok=ok, status=str(sol.status), iterations=int(sol.iterations),
        solve_time_s=float(sol.solve_time), build_time_s=build_s,
        objective=float(sol.obj_val) if ok else float("nan"), task_slack=x[n: n + t],
        collision_violation=max(viol, 0.0), active_collisions=act_c, active_joint_bounds=act_j,
        num_constraints=len(prob.b), problem=prob,
    )
