"""STORM-style sampling MPC (MPPI) over joint accelerations, with the IDF heuristic of eq. (4).

Pure torch on any device; no transport. The controller depends on a
:class:`~idf.control.provider.DistanceProvider` for Γ (the service passes a Zenoh adapter, tests an
analytic one).

State x = (q, q̇) in rad, rad/s; control u = q̈ in rad/s². The policy is one diagonal Gaussian per
horizon step, mean μ_h and standard deviation σ_h (H, dof). One :meth:`Mppi.step`:

1. **shift** μ, σ by the time elapsed since the previous step (linear interpolation in time; past
   the horizon the last step is repeated, or μ zero-filled with ``shift="zero"``);
2. **sample** N sequences u = μ + σ ⊙ ε, where ε is white noise at ``knots`` points interpolated
   linearly over the horizon (smooth samples, STORM's knot sampling); particle 0 is the mean itself,
   particle 1 a full brake, a ``null_fraction`` of particles are zero accelerations (coasting);
3. **heuristic** (if enabled and obstacles exist): Γ and ∂Γ/∂q at the current state, closest pair,
   reprojection of the samples with eq. (4) (:mod:`idf.control.reprojection`): with one f_c from
   the measured state (``evaluation="current"``), or per sample and step inside the rollout from
   the predicted velocities (``"rollout"``, for a ``fraction`` of the samples);
4. clamp u to the acceleration limits and **roll out** the double integrator with velocity limits
   over the step durations dt_h: q̇_{h+1} = clip(q̇_h + u_h dt_h), q_{h+1} = q_h + ½(q̇_h + q̇_{h+1}) dt_h
   (with ``rollout_impl`` "warp", the default on CUDA, steps 2–4 after the noise draw are one
   launch, :mod:`idf.control.rollout_warp`; the "rollout" evaluation of eq. (4) stays in torch);
5. **FK** of the end effector for all N·H states (:class:`~idf.control.batched_fk.BatchedFK`);
6. **cost** per state (see :class:`CostConfig`), discounted by γ^h, plus terminal terms: the
   terms that need no distances first, while the collision query (7) is in flight — among them
   self-collision, a hinge on the sphere lower bound of each link pair's distance
   (:mod:`idf.control.self_distance`: the coarse model everywhere, the fine one where the coarse
   bound is inside the margin);
7. **collision** query: per state and link, min over obstacle spheres of Γ − r (no gradients),
   on a worker thread while FK and the other costs are computed (``overlap_query``); obstacles
   are taken as static over the horizon (their current positions), or, with
   ``obstacle_prediction`` τ and velocities given, moving at constant velocity up to τ (one query
   per predicted time); its hinge cost joins the sum;
8. **update** (eq. 3): w_i ∝ exp(−(C_i − min C)/λ), with λ = temperature · (median C − min C) when
   ``relative_temperature`` (scale-free, robust to collision outliers), μ_h ← (1 − α_μ) μ_h + α_μ Σ w_i u_ih,
   σ²_h ← (1 − α_Σ) σ²_h + α_Σ Σ w_i (u_ih − μ_h)², clamped to [σ_floor², σ_max²], where σ_floor
   is ``min_std`` from ``precision_radius`` off the goal and falls linearly to ``precision_std`` at it;
9. return the first mean action μ_0 (rad/s²).

Step durations: uniform ``dt`` = 0.05 s by default, so H = 30 looks ahead 1.5 s. The policy is
shifted by the time measured between steps (nominal ``control_dt`` = 0.02 s), interpolating
linearly between steps. STORM's growing schedule (``dt_traj_params``) is available with
``base_ratio`` < 1: the first base_ratio·H steps last ``dt``, the rest grow linearly to ``max_dt``
(STORM: 0.02 s, 0.5, 0.2 s → 2.04 s). On an obstacle-free reach benchmark (6 goals, N = 500) the
uniform 0.05 s schedule needed ≈ 72 iterations, STORM's ≈ 110.
Frames: positions and goals in the robot base frame.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from idf.model.torch_model import resolve_device  # noqa: F401 - re-exported: device names for MPPI

from idf import validate
from idf.control.batched_fk import BatchedFK, rotation_error
from idf.control.provider import DistanceProvider, MinDistances
from idf.control.rollout_warp import Reprojection, sample_rollout_warp
from idf.control.self_distance import METHODS as SELF_DISTANCE_IMPLS
from idf.control.self_distance import SelfDistance
from idf.control.tasks import PoseGoal
from idf.control.reprojection import (
    ClosestPair,
    HeuristicConfig,
    closest_pair,
    correction_coefficient,
    reproject,
    reproject_step,
    unit,
)
from idf.errors import ConfigError, ValidationError
from idf.robot import Robot

# Most N·H states one step may roll out (STORM's Franka default: 500 × 30 = 15 000): beyond it the
# batches of sampling, FK and the collision query would not fit a step's memory or time.
MAX_ROLLOUT_STATES = 1 << 21
# Per-step timing (MppiStep.timing). With the one-launch path (rollout_impl "warp") "sampling" is the
# noise draw only and "rollout" holds the particles, eq. (4) and the clamp too; "heuristic" is f_c.
STAGES = ("shift", "sampling", "state_query", "heuristic", "rollout", "fk", "cost", "collision", "update")


@dataclass(frozen=True)
class CostConfig:
    """Cost weights. Per-state terms are summed over the horizon with discount γ^h."""

    position: float = 100.0  # [cost]/[m] on ‖p_ee − p_goal‖
    orientation: float = 60.0  # [cost] on sin(θ/2), θ the angle to the goal orientation
    terminal: float = 10.0  # multiplier of the goal cost added once for the last state
    joint_limit: float = 1000.0  # [cost]/[rad] hinge of the braking position beyond the soft limits
    joint_limit_margin: float = 0.05  # [rad] soft limits this far inside the URDF limits
    stop: float = 100.0  # [cost]/[(rad/s)²] on velocity exceeding a_stop · (time left in horizon)
    stop_deceleration: float = 1.5  # [rad/s²] a_stop
    # [cost]/[(rad/s)²] on ‖q̇_H‖²: plans that end at rest, so the arm settles at the goal instead of
    # overshooting its tolerance (CPU pilot, fig2, 48 seeds, goal held 0.5 s: 1 → 0.81, 30 → 0.94,
    # iterations unchanged; bench/results/mppi-pilot-cpu-hold{,-2}.json, session 14)
    terminal_velocity: float = 30.0
    collision: float = 5000.0  # [cost] per link and state at Γ − r = 0, linear hinge
    collision_margin: float = 0.05  # [m] the hinge starts at Γ − r = margin
    # [cost] per link pair and state at a sphere self-distance of 0 (linear hinge; 0: no term). The
    # spheres (idf.spheres; inside the margin the fine model) bound the exact distance from below,
    # by ≤ 3 cm (median 1.7 cm) on the Panda, so the hinge starts at margin + 1–3 cm of true clearance.
    self_collision: float = 5000.0
    self_collision_margin: float = 0.01  # [m]
    control: float = 0.0  # [cost]/[(rad/s²)²] on ‖u‖²
    discount: float = 0.98  # γ

    def __post_init__(self) -> None:
        for name in ("position", "orientation", "terminal", "joint_limit", "joint_limit_margin", "stop",
                     "stop_deceleration", "terminal_velocity", "collision", "self_collision", "control"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):  # NaN, inf refused
                raise ConfigError(f"cost.{name}: {getattr(self, name)}, expected finite and ≥ 0")
        for name in ("collision_margin", "self_collision_margin"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"cost.{name}: {getattr(self, name)} m, expected > 0")
        if not 0 < self.discount <= 1:
            raise ConfigError(f"cost.discount: {self.discount}, expected in (0, 1]")


@dataclass(frozen=True)
class MppiConfig:
    """Sampling MPC settings. N = 500, H = 30 are STORM's Franka defaults; the rest were tuned on
    reaching benchmarks here (see the module docstring)."""

    particles: int = 500  # N
    horizon: int = 30  # H
    dt: float = 0.05  # [s] rollout step (the first base_ratio·H steps when the schedule grows)
    base_ratio: float = 1.0  # fraction of the horizon at dt; the rest grows linearly to max_dt
    max_dt: float = 0.2  # [s] last step when base_ratio < 1 (STORM: dt 0.02, ratio 0.5, max 0.2)
    control_dt: float = 0.02  # [s] nominal period between steps: default shift, q_next
    temperature: float = 0.1  # λ; in units of (median − min) of the costs when relative, else [cost]
    relative_temperature: bool = True  # scale λ by the spread of the costs each iteration
    step_size_mean: float = 0.9  # α_μ
    step_size_cov: float = 0.1  # α_Σ (0 keeps σ fixed)
    init_std: float = 1.5  # [rad/s²] initial σ
    min_std: float = 0.1  # [rad/s²]
    # [rad/s²] σ's floor at the goal, rising linearly to min_std at ``precision_radius`` [m] from it.
    # The 0.1 floor spreads the horizon's end by centimetres, which smooths the goal cone: the mean
    # crept at ~4 mm/s in the last 1–2 cm, and goals a passing sphere pushes the arm off were not
    # re-entered within the 1 cm tolerance in 15 s (fig2 seeds 43 and 80, H100 exp-mppi, session 17).
    # A low floor everywhere slows the reach instead (session 14's pilot: 288 → 418 iterations).
    # precision_std ≥ min_std turns this off.
    precision_std: float = 0.02
    precision_radius: float = 0.05
    max_std: float = 3.0  # [rad/s²]
    knots: int = 8  # noise knots over the horizon, at most H used (0: independent noise per step)
    # Draw the knot noise ε once (at reset) and reuse it every iteration, u = μ + σ ⊙ ε: STORM's
    # ``fixed_samples`` (its Franka default, with Halton knots); False draws new noise each step.
    fixed_samples: bool = False
    null_fraction: float = 0.01  # share of zero-acceleration particles
    brake_particle: bool = True  # include a full-braking sequence
    max_acceleration: float = 5.0  # [rad/s²] sampling bound, capped by the robot's limits
    velocity_scale: float = 1.0  # fraction of the robot's velocity limits used in rollouts
    shift: str = "repeat"  # "repeat" | "zero": how the mean is filled past the horizon
    overlap_query: bool = True  # run the rollout distance query on a worker thread during FK/costs
    # [s] τ: moving obstacles (points given with velocities) are predicted at constant velocity in
    # the rollouts, at min(t_h, τ) for the state at time t_h; 0: taken as static over the horizon.
    # One distance query per distinct predicted time (τ/dt + 1 of them), all in flight at once when
    # the provider has ``min_distance_values_many`` (the Zenoh client), else one after another.
    obstacle_prediction: float = 0.0
    rollout_impl: str = "auto"  # "torch" (a loop over H) | "warp" (one launch) | "auto": warp on CUDA
    # the self-collision bound's evaluation (SelfDistance's method): "groups" | "gather" | "warp"
    # (one launch, no host sync) | "auto": warp on CUDA, groups on the CPU
    self_distance_impl: str = "auto"
    # On CUDA, synchronize at every stage boundary so each stage's time is its device time; False
    # lets the launches run ahead of the device (stage times then fall where the host waits;
    # "total" stays exact).
    stage_sync: bool = True
    seed: int = 0
    cost: CostConfig = field(default_factory=CostConfig)
    heuristic: HeuristicConfig = field(default_factory=HeuristicConfig)

    def __post_init__(self) -> None:
        if self.particles < 2 or self.horizon < 1 or self.particles * self.horizon > MAX_ROLLOUT_STATES:
            raise ConfigError(
                f"particles/horizon: {self.particles}/{self.horizon}, expected particles ≥ 2, horizon ≥ 1 and "
                f"particles · horizon ≤ {MAX_ROLLOUT_STATES} rollout states"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**63:
            raise ConfigError(f"seed: {self.seed!r}, expected an integer in [0, 2^63)")
        for name in ("dt", "max_dt", "control_dt", "temperature", "max_acceleration", "min_std", "init_std",
                     "max_std", "precision_std", "precision_radius"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{name}: {getattr(self, name)}, expected a finite value")
        if not (self.dt > 0 and self.control_dt > 0 and (self.base_ratio >= 1 or self.max_dt >= self.dt)):
            raise ConfigError(
                f"dt/max_dt/control_dt: {self.dt}/{self.max_dt}/{self.control_dt} s, expected "
                f"dt > 0, control_dt > 0 and (with base_ratio < 1) max_dt ≥ dt"
            )
        if not 0 < self.base_ratio <= 1:
            raise ConfigError(f"base_ratio: {self.base_ratio}, expected in (0, 1]")
        if self.temperature <= 0:
            raise ConfigError(f"temperature: {self.temperature}, expected > 0")
        for name in ("step_size_mean", "step_size_cov", "null_fraction", "velocity_scale"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ConfigError(f"{name}: {v}, expected in [0, 1]")
        if not (self.precision_std > 0 and self.precision_radius > 0):
            raise ConfigError(f"precision_std: {self.precision_std} rad/s², precision_radius: {self.precision_radius} m; "
                              f"expected both > 0")
        if not 0 < self.min_std <= self.init_std <= self.max_std:
            raise ConfigError(
                f"min_std/init_std/max_std: {self.min_std}/{self.init_std}/{self.max_std} rad/s², "
                f"expected 0 < min ≤ init ≤ max"
            )
        if self.knots == 1 or self.knots < 0:
            raise ConfigError(f"knots: {self.knots}, expected 0 (white noise) or ≥ 2")
        if self.shift not in ("repeat", "zero"):
            raise ConfigError(f"shift: {self.shift!r}, expected 'repeat' or 'zero'")
        if self.rollout_impl not in ("auto", "torch", "warp"):
            raise ConfigError(f"rollout_impl: {self.rollout_impl!r}, expected 'auto', 'torch' or 'warp'")
        if self.self_distance_impl not in SELF_DISTANCE_IMPLS:
            raise ConfigError(f"self_distance_impl: {self.self_distance_impl!r}, expected one of {SELF_DISTANCE_IMPLS}")
        if self.max_acceleration <= 0:
            raise ConfigError(f"max_acceleration: {self.max_acceleration}, expected > 0")
        if not (math.isfinite(self.obstacle_prediction) and self.obstacle_prediction >= 0):
            raise ConfigError(f"obstacle_prediction: {self.obstacle_prediction} s, expected finite and ≥ 0")

    def step_durations(self) -> np.ndarray:
        """dt_h (H,) in s: ``dt`` for the first round(base_ratio·H) steps, then linear to max_dt."""
        H = self.horizon
        nb = max(1, min(H, int(round(self.base_ratio * H))))
        rest = np.linspace(self.dt, self.max_dt, H - nb + 1)[1:] if H > nb else np.zeros(0)
        return np.concatenate([np.full(nb, self.dt), rest])


@dataclass
class MppiStep:
    """What one iteration returns."""

    action: np.ndarray  # (dof,) [rad/s²] first mean acceleration μ_0 after the update
    q_next: np.ndarray  # (dof,) [rad] state after one control period (control_dt) under ``action``
    qd_next: np.ndarray  # (dof,) [rad/s]
    iteration: int
    cost_min: float  # lowest sampled sequence cost
    cost_mean: float
    best_terms: dict[str, float]  # weighted cost terms of the best sequence
    min_rollout_distance: float  # [m] min Γ − r over all rollout states (inf without obstacles)
    fc: float  # eq. (4) correction coefficient at the current state (0 when off)
    fc_mean: float  # mean f_c over the reprojected samples and steps ("rollout"); = fc for "current"
    closest: ClosestPair | None  # closest link/obstacle pair at the current state
    timing: dict[str, float]  # [s] per stage (STAGES) and "total"
    query_s: float = float("nan")  # [s] duration of the rollout distance query itself (overlapped)
    query_compute_s: float = float("nan")  # [s] of which the server's compute (decode → encode), if known
    # [m] the plan's (the mean particle's rollout) smallest sphere self-distance (a lower bound of
    # the exact one; inf without the self-collision term)
    plan_self_distance: float = float("inf")


def rollout(
    q0: torch.Tensor,
    qd0: torch.Tensor,
    u: torch.Tensor,
    dt: torch.Tensor,
    v_max: torch.Tensor,
    correct: Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Double integrator with velocity limits: controls u (N, H, dof) rad/s² from (q0, qd0) (dof,).

    Returns the states after each step, q (N, H, dof) rad and q̇ (N, H, dof) rad/s. Positions use the
    trapezoid of the (clipped) velocities; the loop runs over H only. ``correct(h, q_h, q̇_h, u_h)``,
    if given, replaces the controls of step h (N, dof) from the predicted state before that step
    (the eq. (4) heuristic at predicted states); ``u[:, h]`` is overwritten with what was applied.
    """
    N, H, _ = u.shape
    q = q0.expand(N, -1)
    v = qd0.expand(N, -1)
    qs, vs = [], []
    for h in range(H):
        if correct is not None:
            u[:, h] = correct(h, q, v, u[:, h])
        v_new = torch.clamp(v + u[:, h] * dt[h], -v_max, v_max)
        q = q + (v + v_new) * (0.5 * dt[h])
        v = v_new
        qs.append(q)
        vs.append(v)
    return torch.stack(qs, 1), torch.stack(vs, 1)


def _prediction_groups(dts: np.ndarray, tau: float) -> list[tuple[float, np.ndarray]]:
    """Horizon steps grouped by the time their obstacles are predicted at: the state after step h
    (at t_h = dt_0 + … + dt_h) sees them at min(t_h, τ) s; one group per distinct time, in order
    (all steps at τ share the last one). τ = 0: one group at 0 (static)."""
    t_end = np.cumsum(np.asarray(dts, np.float64))
    t_pred = np.round(np.minimum(t_end, tau), 9)
    return [(float(t), np.flatnonzero(t_pred == t)) for t in np.unique(t_pred)]


def _interpolation_matrix(horizon: int, knots: int) -> np.ndarray:
    """(H, knots) linear interpolation from equally spaced knots to the H steps, each row scaled
    to unit norm: a blend (1 − f) ε_a + f ε_b of unit-variance knots has variance (1 − f)² + f²
    (½ midway), so unscaled, Var(u_h) = c_h σ_h² < σ_h² and the covariance update (which
    estimates Var(u_h)) shrinks σ_h by c_h every iteration even with uninformative weights."""
    if knots == 0:
        return np.eye(horizon)
    pos = np.linspace(0, knots - 1, horizon)
    lo = np.minimum(np.floor(pos).astype(int), knots - 2)
    frac = pos - lo
    M = np.zeros((horizon, knots))
    M[np.arange(horizon), lo] = 1 - frac
    M[np.arange(horizon), lo + 1] = frac
    return M / np.sqrt((M * M).sum(1, keepdims=True))


class _Stopwatch:
    def __init__(self, device: torch.device, sync: bool = True):
        self.sync = sync and device.type == "cuda"
        self.times: dict[str, float] = {s: 0.0 for s in STAGES}
        self.t = self.t0 = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.sync:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.times[stage] += now - self.t
        self.t = now

    def total(self) -> dict[str, float]:
        return {**self.times, "total": self.t - self.t0}


class Mppi:
    """The sampling MPC. Allocates its constants once; call :meth:`step` every control period.

    Args:
        robot: limits and kinematics (``Robot``).
        provider: where Γ comes from; required only when obstacles are passed to :meth:`step`.
        config: :class:`MppiConfig`.
        device: "cpu", "cuda[:i]" or "auto".
    """

    def __init__(
        self,
        robot: Robot,
        provider: DistanceProvider | None = None,
        config: MppiConfig | None = None,
        device: str = "cpu",
    ):
        self.robot = robot
        self.provider = provider
        self.cfg = config or MppiConfig()
        self.device = resolve_device(device)
        self.dof = robot.dof
        self.fk = BatchedFK(robot)
        # the robot against itself: a sphere lower bound per link pair for every rollout state
        self.self_distance = (SelfDistance(robot, self.fk, method=self.cfg.self_distance_impl)
                              if self.cfg.cost.self_collision > 0 and robot.self_collision_pairs else None)
        dev, f32 = self.device, torch.float32
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=f32, device=dev)  # noqa: E731
        acc = np.full(self.dof, self.cfg.max_acceleration)
        if robot.acceleration_limits is not None:
            acc = np.minimum(acc, robot.acceleration_limits)
        self.a_max = t(acc)
        self._v_max_np = robot.velocity_limits * self.cfg.velocity_scale
        self.v_max = t(self._v_max_np)
        m = self.cfg.cost.joint_limit_margin
        self.q_lo, self.q_hi = t(robot.lower + m), t(robot.upper - m)
        self.q_min, self.q_max = t(robot.lower), t(robot.upper)  # the distance queries stay inside
        impl = self.cfg.rollout_impl
        self._warp_rollout = impl == "warp" or (impl == "auto" and torch.device(dev).type == "cuda")
        dts = self.cfg.step_durations()
        self.dt = t(dts)
        self.t_start = t(np.concatenate([[0.0], np.cumsum(dts)[:-1]]))  # start time of each step
        self.t_left = t(dts.sum() - np.cumsum(dts))  # horizon time left after each state
        self.discount = t(self.cfg.cost.discount ** np.arange(self.cfg.horizon))
        self.prediction_groups = _prediction_groups(dts, self.cfg.obstacle_prediction)
        knots = min(self.cfg.knots, self.cfg.horizon) if self.cfg.horizon >= 2 else 0
        self.interp = t(_interpolation_matrix(self.cfg.horizon, knots))
        self.n_noise = knots if knots else self.cfg.horizon
        self.n_zero = int(math.floor(self.cfg.null_fraction * self.cfg.particles))
        self.gen = torch.Generator(device=dev)
        self._pool: ThreadPoolExecutor | None = None
        self.last_query_s = float("nan")  # round trip of the last rollout distance query
        self.last_query_compute_s = float("nan")  # its server compute time, where the provider says
        self.last_controls: torch.Tensor | None = None
        self.reset()

    # ------------------------------------------------------------------------------ policy
    def reset(self) -> None:
        """Zero mean, initial σ, iteration counter to 0, sampler re-seeded."""
        H, n = self.cfg.horizon, self.dof
        self.mean = torch.zeros(H, n, device=self.device)
        self.std = torch.full((H, n), self.cfg.init_std, device=self.device)
        self.iteration = 0
        self.gen.manual_seed(self.cfg.seed)
        self._fixed_eps = self._noise() if self.cfg.fixed_samples else None

    def _noise(self) -> torch.Tensor:
        """ε (N, H, dof): white noise at the knots, interpolated over the horizon."""
        eps = torch.randn(self.cfg.particles, self.n_noise, self.dof, generator=self.gen, device=self.device)
        return torch.einsum("hk,nkj->nhj", self.interp, eps)

    def shift(self, elapsed: float) -> None:
        """Advance the policy by ``elapsed`` s: μ_h, σ_h become their values at t_h + elapsed,
        linearly interpolated between step start times t_h (an exact index shift when elapsed is
        a multiple of uniform steps); past the horizon the last step is repeated (or μ is 0)."""
        if elapsed <= 0:
            return
        H = self.cfg.horizon
        times = self.t_start + elapsed
        hi = torch.searchsorted(self.t_start, times, right=True).clamp(1, H - 1) if H > 1 else None
        if hi is None:
            mean, std = self.mean, self.std
        else:
            lo = hi - 1
            frac = ((times - self.t_start[lo]) / (self.t_start[hi] - self.t_start[lo])).clamp(0, 1)[:, None]
            mean = torch.lerp(self.mean[lo], self.mean[hi], frac)
            std = torch.lerp(self.std[lo], self.std[hi], frac)
        if self.cfg.shift == "zero":
            beyond = times >= self.t_start[-1] + self.dt[-1]
            mean = torch.where(beyond[:, None], torch.zeros_like(mean), mean)
        self.mean, self.std = mean, std

    def _eps(self) -> torch.Tensor:
        return self._fixed_eps if self._fixed_eps is not None else self._noise()

    @property
    def _first_sampled(self) -> int:
        """Particles before this one are nominal: the mean, the brake, the coasting ones."""
        return 1 + int(self.cfg.brake_particle) + self.n_zero

    def _sample(self, qd0: torch.Tensor, eps: torch.Tensor | None = None) -> torch.Tensor:
        u = self.mean + self.std * (self._eps() if eps is None else eps)
        u[0] = self.mean
        first = 1
        if self.cfg.brake_particle:
            # |q̇| decreases at a_max until 0: v(t) = sign(v0) max(|v0| - a t, 0)
            t_end = self.t_start + self.dt
            v_a = torch.sign(qd0) * (qd0.abs() - self.a_max * self.t_start[:, None]).clamp_min(0)
            v_b = torch.sign(qd0) * (qd0.abs() - self.a_max * t_end[:, None]).clamp_min(0)
            u[1] = (v_b - v_a) / self.dt[:, None]
            first = 2
        if self.n_zero:
            u[first : first + self.n_zero] = 0.0
        return u

    def _reprojected_rows(self) -> slice:
        """The particles eq. (4) changes: ``heuristic.fraction`` of the sampled ones, never the
        nominal particles (the mean, the brake and the coasting sequences), which keep the plan
        itself (and the stop) available to the update — reprojecting the mean too left the robot
        unable to approach a goal next to an obstacle (fig2 seed 58: stalled 1.7 cm short for 15 s)."""
        N, first = self.cfg.particles, self._first_sampled
        n_mod = int(round(self.cfg.heuristic.fraction * (N - first)))
        return slice(N - n_mod, N)  # the sampled particles are exchangeable: take the last n_mod

    def _corrector(self, q0: torch.Tensor, d0: torch.Tensor, g: torch.Tensor):
        """Per-step eq. (4) at predicted states for :func:`rollout`: the samples chosen by
        ``heuristic.fraction`` (never the mean, brake and coasting particles) within the first
        ``heuristic.steps`` steps; clamps the result to the acceleration limits."""
        hc = self.cfg.heuristic
        rows = self._reprojected_rows()
        n_mod = rows.stop - rows.start
        steps = hc.horizon_steps(self.cfg.horizon)
        self._fc_sum, self._fc_count = 0.0, 0
        sums = []

        def correct(h, q, v, u_h):
            if h >= steps or n_mod == 0:
                return u_h
            new, fc = reproject_step(u_h[rows], q[rows], v[rows], q0, d0, g, hc)
            sums.append(fc.sum())
            out = u_h.clone()
            out[rows] = torch.maximum(torch.minimum(new, self.a_max), -self.a_max)
            if h == steps - 1 or h == self.cfg.horizon - 1:
                self._fc_sum = float(torch.stack(sums).sum())
                self._fc_count = n_mod * len(sums)
            return out

        return correct

    def _submit(self, flat: np.ndarray, points: np.ndarray, radii: np.ndarray, gradients: bool = False,
                velocities: np.ndarray | None = None):
        """Start a distance query (the rollout states', or with ``gradients`` the current state's)
        on the worker thread; returns a callable giving (MinDistances, round-trip seconds, the
        server's compute seconds — the provider's ``last_compute_s``, NaN if it has none).

        With ``velocities`` (the rollout query with obstacle prediction), the states (N·H, dof)
        are queried per group of horizon steps that share a predicted time t (``prediction_groups``),
        against the points moved to p + v t — together through the provider's
        ``min_distance_values_many`` if it has one, else one by one (seconds summed) — and the
        distances are put back in (N·H, K) order."""

        values = None if gradients else getattr(self.provider, "min_distance_values", None)

        def one(qs, pts):
            t0 = time.perf_counter()
            if values is not None:  # distances only: no arg-mins over the wire
                md = MinDistances(values(qs, pts, radii), None, None)
            else:
                md = self.provider.min_distances(qs, pts, radii, gradients=gradients)
            return md, time.perf_counter() - t0, float(getattr(self.provider, "last_compute_s", float("nan")))

        many = getattr(self.provider, "min_distance_values_many", None)

        def predicted():
            N, H = self.cfg.particles, self.cfg.horizon
            states = flat.reshape(N, H, self.dof)
            groups = [(states[:, steps].reshape(-1, self.dof), (points + velocities * t_pred).astype(np.float32))
                      for t_pred, steps in self.prediction_groups]
            if many is not None:  # every group in flight at once
                t0 = time.perf_counter()
                ds = many(groups, radii)
                secs = time.perf_counter() - t0
                compute = float(getattr(self.provider, "last_compute_s", float("nan")))
            else:  # one after another
                results = [one(qs, pts) for qs, pts in groups]
                ds = [md.distances for md, _, _ in results]
                secs, compute = sum(r[1] for r in results), sum(r[2] for r in results)
            dist = np.empty((N, H, np.shape(ds[0])[-1]), np.float32)
            for (_, steps), d in zip(self.prediction_groups, ds):
                dist[:, steps] = np.asarray(d, np.float32).reshape(N, len(steps), -1)
            return MinDistances(dist.reshape(N * H, -1), None, None), secs, compute

        query = (lambda: one(flat, points)) if velocities is None else predicted
        if not self.cfg.overlap_query:
            result = query()
            return lambda: result
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mppi-query")
        fut = self._pool.submit(query)
        return fut.result

    def close(self) -> None:
        """Stop the query worker thread (if one was started)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    # ------------------------------------------------------------------------------ costs
    def _costs(
        self,
        u: torch.Tensor,
        q: torch.Tensor,
        qd: torch.Tensor,
        p_ee: torch.Tensor,
        R_ee: torch.Tensor,
        p_goal: torch.Tensor,
        R_goal: torch.Tensor | None,
        poses=None,
    ) -> dict[str, torch.Tensor]:
        """The weighted, discounted per-term (N,) costs that need no distance query (goal, limits,
        stopping, self-collision, control, terminal): computed while the rollout query is in flight.
        ``poses``: the FK joint poses of q (N·H states) from the FK stage, reused for the spheres."""
        c = self.cfg.cost
        goal = c.position * (p_ee - p_goal).norm(dim=-1)
        if R_goal is not None:
            goal = goal + c.orientation * rotation_error(R_ee, R_goal)
        q_stop = q + qd * qd.abs() / (2.0 * self.a_max)  # where each joint stops braking at a_max
        limits = c.joint_limit * ((q_stop - self.q_hi).clamp_min(0) + (self.q_lo - q_stop).clamp_min(0)).sum(-1)
        excess = (qd.abs() - c.stop_deceleration * self.t_left[:, None]).clamp_min(0)
        stop = c.stop * (excess * excess).sum(-1)
        terms = {"goal": goal, "joint_limits": limits, "stop": stop}
        if self.self_distance is not None:  # (N, H, link pairs) m, hinge summed over the pairs
            d_self = self.self_distance.link_pair_distances(q, poses, refine_below=c.self_collision_margin)
            self._plan_self = d_self[0].min()
            m = c.self_collision_margin
            terms["self_collision"] = c.self_collision * ((m - d_self).clamp_min(0) / m).sum(-1)
        if c.control:
            terms["control"] = c.control * (u * u).sum(-1)
        out = {k: (v * self.discount).sum(-1) for k, v in terms.items()}
        out["terminal"] = c.terminal * goal[:, -1] + c.terminal_velocity * (qd[:, -1] ** 2).sum(-1)
        return out

    def _collision_cost(self, dist: torch.Tensor) -> torch.Tensor:
        """The discounted (N,) collision cost of per-link distances ``dist`` (N, H, links) m: a
        hinge on Γ − r below the margin, summed over links and steps."""
        c = self.cfg.cost
        per_step = c.collision * ((c.collision_margin - dist).clamp_min(0) / c.collision_margin).sum(-1)
        return (per_step * self.discount).sum(-1)

    # ------------------------------------------------------------------------------ step
    def _inputs(self, q, qd, goal, points, radii):
        q = validate.array(q, "q", (self.dof,))
        qd = validate.array(qd, "qd", (self.dof,))
        goal = PoseGoal.parse(goal)
        if points is not None:
            points = validate.array(points, "points", (None, 3), np.float32)
            if len(points) == 0:
                points = None
        if points is not None:
            if self.provider is None:
                raise ConfigError("obstacles given but the Mppi was built without a distance provider")
            radii = (
                np.zeros(len(points), np.float32)
                if radii is None
                else validate.array(radii, "radii", (len(points),), np.float32)
            )
            if np.any(radii < 0):
                raise ValidationError(f"radii: expected ≥ 0 m, got {radii.min()}")
        return q, qd, goal, points, radii

    def step(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        goal: PoseGoal | np.ndarray,
        points: np.ndarray | None = None,
        radii: np.ndarray | None = None,
        elapsed: float | None = None,
        velocities: np.ndarray | None = None,
    ) -> MppiStep:
        """One MPC iteration from the measured state.

        Args:
            q, qd: (dof,) joint positions (rad) and velocities (rad/s).
            goal: end-effector goal in the base frame: a :class:`~idf.control.tasks.PoseGoal`,
                a (4, 4) pose, or a (3,) position (position-only: no orientation cost).
            points, radii: obstacle spheres, centres (S, 3) m in the base frame and radii (S,) m.
            elapsed: time since the previous step (s) to shift the policy by; default
                ``cfg.control_dt``.
            velocities: (S, 3) m/s of the obstacle points (0 for static ones); with
                ``cfg.obstacle_prediction`` > 0 the rollouts see them move (ignored otherwise).
        """
        q_np, qd_np, goal, points, radii = self._inputs(q, qd, goal, points, radii)
        if points is None or self.cfg.obstacle_prediction == 0.0 or velocities is None:
            velocities = None
        else:
            velocities = validate.array(velocities, "velocities", (len(points), 3), np.float64)
            if not np.any(velocities):
                velocities = None
        cfg, dev = self.cfg, self.device
        hc = cfg.heuristic
        sw = _Stopwatch(dev, cfg.stage_sync)
        state_pending = None
        if points is not None and hc.enabled:  # Γ, ∂Γ/∂q at the current state, while sampling
            state_pending = self._submit(q_np[None].astype(np.float32), points, radii, gradients=True)
        if self.iteration > 0:
            self.shift(cfg.control_dt if elapsed is None else float(elapsed))
        sw.lap("shift")
        q0 = torch.as_tensor(q_np, dtype=torch.float32, device=dev)
        qd0 = torch.as_tensor(qd_np, dtype=torch.float32, device=dev)
        eps = self._eps()
        sw.lap("sampling")

        closest, fc, correct, reprojection = None, 0.0, None, None
        if state_pending is not None:
            md, _, _ = state_pending()
            closest = closest_pair(md)
            sw.lap("state_query")
            # f_c from (dof,)-sized values on the host: no device round trip before the rollout
            g_host = torch.as_tensor(np.asarray(closest.gradient), dtype=torch.float32)
            d_host = torch.tensor(closest.distance, dtype=torch.float32)
            v_gate = torch.as_tensor(qd_np, dtype=torch.float32)
            if hc.lookahead > 0:  # the velocity the plan is heading for: q̇ + τ μ₀
                v_gate = v_gate + hc.lookahead * self.mean[0].to("cpu", torch.float32)
            fc = float(correction_coefficient(d_host, v_gate, g_host, hc))
            if hc.evaluation == "current":
                rows = self._reprojected_rows()
                if fc > 0 and rows.stop > rows.start:
                    reprojection = Reprojection(unit(g_host).to(dev), fc, rows.start, hc.horizon_steps(cfg.horizon),
                                                hc.mode == "reflect", hc.repulsion)
            else:
                correct = self._corrector(q0, d_host.to(dev), g_host.to(dev))
            sw.lap("heuristic")
        if correct is None and self._warp_rollout:  # particles, eq. (4), clamp, rollout: one launch
            u, qs, qds = sample_rollout_warp(q0, qd0, self.mean, self.std, eps, self.a_max, self.t_start, self.dt,
                                             self.v_max, brake=cfg.brake_particle, first_sampled=self._first_sampled,
                                             reprojection=reprojection)  # fmt: skip
        else:
            u = self._sample(qd0, eps)
            if reprojection is not None:  # (rows: the reprojected particles, set with it)
                u[rows] = reproject(u[rows], g_host.to(dev), fc, hc)
            u = torch.maximum(torch.minimum(u, self.a_max), -self.a_max)
            qs, qds = rollout(q0, qd0, u, self.dt, self.v_max, correct)
        self.last_controls = u  # (N, H, dof) the rolled-out samples (as corrected), for inspection
        fc_mean = self._fc_sum / max(self._fc_count, 1) if correct is not None else fc
        sw.lap("rollout")
        pending = None
        if points is not None:  # the distance query runs while FK and the other costs are computed
            # Rollouts may overshoot a hard limit (the joint-limit cost penalises it); the model is
            # only valid (and a server only answers) within the limits, so query the clamped state.
            q_query = torch.maximum(torch.minimum(qs, self.q_max), self.q_min)
            flat = q_query.reshape(-1, self.dof).cpu().numpy()
            pending = self._submit(flat, points, radii, velocities=velocities)
        # one FK pass for the end effector and (self-collision term) the link spheres
        poses = self.fk.joint_poses(qs.reshape(-1, self.dof))
        p_ee, R_ee = self.fk.ee_pose(qs, poses)
        sw.lap("fk")
        p_goal = torch.as_tensor(goal.position, dtype=torch.float32, device=dev)
        R_goal = None if goal.rotation is None else torch.as_tensor(goal.rotation, dtype=torch.float32, device=dev)
        terms = self._costs(u, qs, qds, p_ee, R_ee, p_goal, R_goal, poses)  # still overlapping the query
        sw.lap("cost")
        dist = None
        if pending is not None:
            md, self.last_query_s, self.last_query_compute_s = pending()
            dist = torch.as_tensor(np.asarray(md.distances, np.float32), device=dev).reshape(*qs.shape[:2], -1)
            terms["collision"] = self._collision_cost(dist)
        total = torch.stack(list(terms.values())).sum(0)
        sw.lap("collision")
        cmin = total.min()
        lam = cfg.temperature
        if cfg.relative_temperature:
            lam = lam * (total.median() - cmin).clamp_min(1e-6)
        w = torch.softmax(-(total - cmin) / lam, dim=0)
        mean_u = torch.einsum("n,nhj->hj", w, u)
        self.mean = (1 - cfg.step_size_mean) * self.mean + cfg.step_size_mean * mean_u
        if cfg.step_size_cov > 0:
            var = torch.einsum("n,nhj->hj", w, (u - self.mean) ** 2)
            var = (1 - cfg.step_size_cov) * self.std**2 + cfg.step_size_cov * var
            # the floor: precision_std at the goal, min_std from precision_radius on (the mean
            # particle's first state stands for the current end effector)
            near = ((p_ee[0, 0] - p_goal).norm() / cfg.precision_radius).clamp(max=1.0)
            low = min(cfg.precision_std, cfg.min_std)
            floor = low + (cfg.min_std - low) * near
            self.std = torch.maximum(var.sqrt(), floor).clamp(max=cfg.max_std)
        action = torch.maximum(torch.minimum(self.mean[0], self.a_max), -self.a_max)
        best_terms = torch.stack(list(terms.values()))[:, torch.argmin(total)]
        stats = torch.stack([cmin, total.mean(), dist.min() if dist is not None else total.new_tensor(math.inf),
                             self._plan_self if self.self_distance is not None else total.new_tensor(math.inf)])
        # one device → host copy (and sync) for everything the step reports
        packed = torch.cat([action, stats, best_terms]).cpu().numpy()
        action_np = packed[: self.dof].astype(np.float64)
        stats_np, best_np = packed[self.dof : self.dof + 4], packed[self.dof + 4 :]
        sw.lap("update")
        self.iteration += 1
        dt0 = cfg.control_dt
        qd_next = np.clip(qd_np + action_np * dt0, -self._v_max_np, self._v_max_np)
        return MppiStep(
            action=action_np,
            q_next=q_np + 0.5 * (qd_np + qd_next) * dt0,
            qd_next=qd_next,
            iteration=self.iteration,
            cost_min=float(stats_np[0]),
            cost_mean=float(stats_np[1]),
            best_terms={k: float(v) for k, v in zip(terms, best_np)},
            min_rollout_distance=float(stats_np[2]),
            fc=fc,
            fc_mean=fc_mean,
            closest=closest,
            timing=sw.total(),
            query_s=self.last_query_s if points is not None else float("nan"),
            query_compute_s=self.last_query_compute_s if points is not None else float("nan"),
            plan_self_distance=float(stats_np[3]),
        )
