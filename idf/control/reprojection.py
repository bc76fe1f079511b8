"""The IDF-gradient sampling heuristic of the paper, equation (4).

At the current state (q, q̇) the distance provider gives, per link k and obstacle sphere s,
Γ_k(q, y_s) − r_s and its gradient ∂Γ_k/∂q. With k̃, s̃ the closest pair, d = Γ_k̃(q, y_s̃) − r_s̃ (m)
and g = ∂Γ_k̃(q, y_s̃)/∂q (m/rad), ĝ = g / ‖g‖ (Γ grows along +ĝ: +ĝ points away from collision),
every sampled joint acceleration u (rad/s²) is reprojected as::

    n      = u · ĝ                            normal component (n < 0: accelerates into the obstacle)
    u_τ    = u − n ĝ                          tangent to the collision boundary (u_τ · ĝ = 0)
    u_rep  = (max(n, 0) + β) ĝ  mode "project"  (the inward normal is removed, plus a push β)
           = (|n| + β) ĝ        mode "reflect"  (the inward normal is mirrored, plus a push β)
    u*     = (1 − f_c) u + f_c (u_τ + u_rep)

so u* keeps its tangent part and its normal becomes n + f_c (max(−n, 0) + β) ("project"; twice the
inward part with "reflect"): unchanged (plus f_c β) when u already points away, shrunk towards 0
(or mirrored) when it points in. The correction coefficient f_c ∈ [0, 1] is::

    s      = clip((d_act − d) / (d_act − d_full), 0, 1)
    ρ(d)   = s² (3 − 2 s)                    smoothstep: 0 for d ≥ d_act, 1 for d ≤ d_full
    c      = q̇ · g / (‖q̇‖ ‖g‖)               cosine similarity, 0 when ‖q̇‖ < v_min (at rest)
    δ(c)   = (r₀ + (1 − r₀)(−c))^p  for c ≤ 0   1 moving straight in, r₀ sideways or at rest,
           = (r₀ (1 − c))^p         for c > 0   0 moving straight away
    f_c    = f_max ρ(d) δ(c)

Where f_c is evaluated (``evaluation``):

* ``"current"`` (default, the paper's reading): one f_c from the measured (q, q̇), applied to
  every sample and horizon step (``steps`` limits it to the first few);
* ``"rollout"``: per sample and step, inside the rollout (:func:`reproject_step`), from the
  *predicted* q̇_{n,h} and Γ linearized at the current state, d ≈ d + g·(q_{n,h} − q); no extra
  distance query. ``fraction`` < 1 leaves a share of the samples as sampled (the mean, brake and
  coasting particles are never changed).

Defaults (:class:`HeuristicConfig`): d_act = 0.20 m, d_full = 0.03 m, p = 1, r₀ = 0, f_max = 1,
β = 0, mode "project", evaluation "current", fraction 1. r₀ = 0 (δ zero at rest) on purpose: with
r₀ = ½ the samples kept being pushed near a goal close to an obstacle and the robot never
settled there (475 vs 370 iterations, fig2, 8 seeds).

Why the heuristic is neutral on fig2 (CPU pilot, bench/mppi_pilot.py, N = 100, H = 20, real
model, 24 seeds; bench/results/mppi-pilot-cpu.json): off 357 / on 363 mean iterations, paired
speed-up 0.99 [0.93, 1.04] (95 % bootstrap), success 0.96 both (one shared collision, seed 12).
The free reach takes ≈ 150–250 iterations; the extra time with the spheres is spent slow near
them (≈ 2.0 s per trial with a link within 10 cm; in seeds 0 and 4 ≈ 1.5 s nearly at rest while
a sphere sweeps past the arm — the "current" gate gives f_c ≈ 0 there, q̇ ≈ 0 or pointing away)
and in a slow final settle (≈ 0.7–0.8 s), common to both arms. Per-sample f_c at predicted
states (which does act while waiting), β ∈ {0.5, 1} rad/s², "reflect", d_act = 0.3 m, fraction
½ and f_max = ½ were all within the seed noise (355–416 vs 391 iterations, 8 seeds). The
samples are not the bottleneck: with a collision cost on every rollout state the baseline does
not drive into the spheres; it waits, because the rollouts see them static at their current
positions. Everything is torch, batched and device-agnostic.

Where the baseline does get stuck (``fig2-slow``: two r = 10 cm spheres overlapping along the
path, ±8 cm at 0.05 Hz, so they block it at every phase and barely move in a trial; same pilot,
N = 100, H = 20, 10 s cap): the baseline goes over the top in every trial (Δz up to +0.25 m),
free seeds in ≈ 200–300 iterations; when both spheres sit high (seeds 5 and 7 of 8) it stays
nearly at rest ≈ 3 cm from the start for ≈ 2.5–3 s (a local minimum: goal pull against the
collision hinge of the elbow/forearm) until the samples find the route over — ≈ 690 iterations.
The heuristic does not free it: at rest (and moving away) the "current" gate gives f_c ≈ 0, the
stuck seeds take the same time with it on. 8 seeds, paired speed-up vs off: on 0.99 [0.86, 1.22];
r₀ = ½ (acts at rest) 0.65 [0.47, 0.84] (pushes the samples off every route, one seed never
reached); "rollout" 0.84 [0.60, 1.06]; "rollout" + "reflect" 0.84 [0.58, 1.04] (one seed not
reached). 24 seeds, off vs on (bench/results/mppi-pilot-cpu-fig2-slow.json): success 0.92 vs
0.88 (unreached within 10 s: 2 vs 3 seeds, no collision in either), mean iterations of the
reached 514 vs 529, paired speed-up 0.94 [0.83, 1.04], wins/losses 9/14, time nearly at rest far
from the goal 2.6 vs 3.1 s per trial. The gate on cos(q̇, ∇Γ) and a gradient of the closest pair
at the current state cannot see a local minimum at rest; the paper's claim is not reproduced here.

A gate that sees where the plan is heading (``lookahead`` τ: the cosine of q̇ + τ μ₀ and ∇Γ, μ₀
the plan's first acceleration, so it acts at rest when the plan pushes into the obstacle; session
10, same pilot, fig2, 8 seeds, τ = 0.3 s): neutral, 0.98× [0.87, 1.09] against off (on: 1.06×
[0.89, 1.20]), min clearance 27 mm against 6–7 mm (bench/results/mppi-pilot-cpu-lookahead.json);
on fig2-slow, where a gate at rest should matter most, slower: 0.91× [0.78, 1.02] (with f_max ½:
0.88× [0.73, 1.00]), wins/losses 2/6 (mppi-pilot-cpu-fig2-slow-lookahead.json). Off by default.

Head-on, where the gate is built to act (``headon``: one r = 12 cm sphere on the middle of the
path, bobbing ±4 cm at 0.1 Hz, met mid-reach at speed; session 12, same pilot, N = 100, H = 20,
24 seeds, 10 s cap; bench/results/mppi-pilot-cpu-headon.json): the baseline goes over the top in
every trial without stopping (its rollouts see the sphere 1 s ahead), in 326 iterations; with
eq. (4) 348, paired speed-up 0.94 [0.85, 1.02], wins/losses 11/13, all reached, no collision; the
fastest baseline passes (148–188 iterations) become the slowest losses (311–315): tilting the
samples along the sphere's tangent plane pulls them off the straight route over it.

With the obstacles predicted at constant velocity in the rollouts (``MppiConfig.obstacle_prediction``
τ = 0.3 s; session 12, fig2, same pilot, 24 seeds; bench/results/mppi-pilot-cpu-fig2-prediction.json)
the baseline waits less for the spheres (0.26 against 0.39 s per trial) and reaches in 315 instead
of 356 iterations (1.13× [1.03, 1.26]); eq. (4) on top of it: 370, slower than the prediction alone.
Where the spheres move slowly the prediction changes little (session 13, same pilot, 24 seeds):
headon 326 → 322 (1.01× [0.91, 1.13]), fig2-slow 489 → 535 among the reached (0.93× [0.80, 1.07],
13 wins / 10 losses, median 504 → 420, 21 of 24 reached in both; files
mppi-pilot-cpu-{headon,fig2-slow}-prediction.json) — so it stays off by default.

With the knot noise's per-step variance fixed (session 14: the blend of two knots had variance
(1 − f)² + f², ½ midway, so the covariance update shrank σ every iteration whatever the weights;
rows now of unit norm), same pilot, fig2, 24 seeds (bench/results/mppi-pilot-cpu-unit-knots.json,
the run before the fix: mppi-pilot-cpu-blend-knots.json): the baseline 356 → 332 iterations
(1.07× [0.97, 1.18], paired across the two runs), eq. (4) still neutral: 342 against 332, paired
0.97× [0.91, 1.03]; init_std 1.0 instead of 1.5 changes nothing (332).

With STORM's own sampler settings instead of ours (``fixed_samples``: one noise draw reused every
iteration, σ₀ = 0.1 rad/s², α_μ = 0.98, α_Σ = 0.7; N = 500, H = 30, fig2, 12 seeds, 12 s cap;
bench/results/mppi-pilot-cpu-fig2-storm-sampler-n500.json) the baseline comes closer to the paper's
"original" row (mean 629 iterations among the reached, paper 663) but reaches in only 5 of 12
trials — it wanders around the goal, the fixed samples cannot settle it — and the heuristic does
not change that: 5 of 12 reached, 598 iterations, paired speed-up 1.01 [0.85, 1.24].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from idf.control.provider import MinDistances
from idf.errors import ConfigError, ValidationError

MODES = ("reflect", "project")
EVALUATIONS = ("rollout", "current")


@dataclass(frozen=True)
class HeuristicConfig:
    """Switch and shape of the eq. (4) reprojection (see the module docstring for formulas)."""

    enabled: bool = True
    activation_distance: float = 0.20  # [m] d_act: f_c = 0 for Γ − r at or beyond this
    full_distance: float = 0.03  # [m] d_full: proximity factor ρ = 1 at or below this
    direction_exponent: float = 1.0  # p of δ(c)
    rest_factor: float = 0.0  # δ at c = 0 (sideways or at rest), in [0, 1]
    max_correction: float = 1.0  # f_max ∈ [0, 1]
    repulsion: float = 0.0  # [rad/s²] β, push along +ĝ scaled by f_c
    mode: str = "project"  # "project" | "reflect"
    steps: int | None = None  # horizon steps reprojected from the first; None = all
    min_speed: float = 1e-3  # [rad/s] below this ‖q̇‖ the cosine is taken as 0
    evaluation: str = "current"  # "current": one f_c at the measured state; "rollout": per sample and step at predicted states
    fraction: float = 1.0  # share of the sampled sequences reprojected (the rest kept as sampled)
    lookahead: float = 0.0  # [s] τ: the "current" gate's velocity is q̇ + τ μ₀ (μ₀ the plan's first acceleration); 0: q̇

    def __post_init__(self) -> None:
        if self.evaluation not in EVALUATIONS:
            raise ConfigError(
                f"heuristic.evaluation: {self.evaluation!r} unknown; expected one of {list(EVALUATIONS)}"
            )
        if not 0.0 <= self.fraction <= 1.0:
            raise ConfigError(f"heuristic.fraction: {self.fraction}, expected in [0, 1]")
        if self.mode not in MODES:
            raise ConfigError(f"heuristic.mode: {self.mode!r} unknown; expected one of {list(MODES)}")
        for name in ("activation_distance", "full_distance", "direction_exponent", "repulsion"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"heuristic.{name}: {getattr(self, name)}, expected a finite value")
        if not self.activation_distance > self.full_distance:
            raise ConfigError(
                f"heuristic.activation_distance: {self.activation_distance} m must exceed "
                f"full_distance {self.full_distance} m"
            )
        if not 0.0 <= self.max_correction <= 1.0:
            raise ConfigError(f"heuristic.max_correction: {self.max_correction}, expected in [0, 1]")
        if not 0.0 <= self.rest_factor <= 1.0:
            raise ConfigError(f"heuristic.rest_factor: {self.rest_factor}, expected in [0, 1]")
        if self.direction_exponent <= 0.0:
            raise ConfigError(f"heuristic.direction_exponent: {self.direction_exponent}, expected > 0")
        if self.repulsion < 0.0:
            raise ConfigError(f"heuristic.repulsion: {self.repulsion} rad/s², expected ≥ 0")
        if not (np.isfinite(self.lookahead) and self.lookahead >= 0.0):
            raise ConfigError(f"heuristic.lookahead: {self.lookahead} s, expected finite and ≥ 0")
        if self.steps is not None and self.steps < 1:
            raise ConfigError(f"heuristic.steps: {self.steps}, expected ≥ 1 or None (all)")


    def horizon_steps(self, horizon: int) -> int:
        """How many of ``horizon`` steps (from the first) eq. (4) changes."""
        return horizon if self.steps is None else min(self.steps, horizon)


@dataclass(frozen=True)
class ClosestPair:
    """The closest link/obstacle pair at one configuration."""

    link: int  # k̃, index into the provider's links
    obstacle: int  # s̃, index into the obstacle points
    distance: float  # [m] Γ_k̃(q, y_s̃) − r_s̃
    gradient: np.ndarray  # (dof,) [m/rad] ∂Γ_k̃(q, y_s̃)/∂q


def closest_pair(md: MinDistances, index: int = 0) -> ClosestPair:
    """k̃ = argmin_k of ``md.distances[index]`` and its obstacle and gradient (gradients required)."""
    if md.gradients is None:
        raise ValidationError("md.gradients: None; the heuristic needs a query with gradients=True")
    d = np.asarray(md.distances[index])
    k = int(np.argmin(d))
    return ClosestPair(
        link=k,
        obstacle=int(md.argmin[index, k]),
        distance=float(d[k]),
        gradient=np.asarray(md.gradients[index, k], dtype=np.float64),
    )


def proximity(distance: torch.Tensor, cfg: HeuristicConfig) -> torch.Tensor:
    """ρ(d) ∈ [0, 1]: smoothstep from 0 at d_act down to 1 at d_full (d in m)."""
    s = ((cfg.activation_distance - distance) / (cfg.activation_distance - cfg.full_distance)).clamp(0, 1)
    return s * s * (3.0 - 2.0 * s)


def correction_coefficient(
    distance: torch.Tensor, qd: torch.Tensor, g: torch.Tensor, cfg: HeuristicConfig
) -> torch.Tensor:
    """f_c ∈ [0, 1] for distances (...,) m, velocities (..., dof) rad/s, gradients (..., dof).

    Zero when the heuristic is disabled, when d ≥ d_act, when not moving towards the obstacle
    (q̇ · g ≥ 0, or at rest), or when the gradient vanishes (no direction to correct along).
    """
    distance = torch.as_tensor(distance, dtype=qd.dtype, device=qd.device)
    if not cfg.enabled:
        return torch.zeros_like(distance)
    speed = qd.norm(dim=-1)
    gnorm = g.norm(dim=-1)
    cos = (qd * g).sum(-1) / (speed * gnorm).clamp_min(1e-12)
    cos = torch.where(speed < cfg.min_speed, torch.zeros_like(cos), cos).clamp(-1.0, 1.0)
    r = cfg.rest_factor
    direction = torch.where(cos <= 0, r + (1.0 - r) * (-cos), r * (1.0 - cos)) ** cfg.direction_exponent
    fc = cfg.max_correction * proximity(distance, cfg) * direction
    return torch.where(gnorm > 1e-9, fc, torch.zeros_like(fc)).clamp(0.0, 1.0)


def unit(g: torch.Tensor) -> torch.Tensor:
    """ĝ = g / ‖g‖ along the last axis (a zero g stays zero)."""
    return g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def decompose(u: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split controls u (..., dof) along the direction of g (dof,) or (..., dof).

    Returns (n, u_τ, ĝ): the normal component n = u·ĝ (...,), the tangent u_τ = u − n ĝ
    (orthogonal to g) and the unit direction ĝ.
    """
    g_hat = unit(g)
    n = (u * g_hat).sum(-1)
    return n, u - n[..., None] * g_hat, g_hat


def repulsion(n: torch.Tensor, g_hat: torch.Tensor, cfg: HeuristicConfig) -> torch.Tensor:
    """u_rep (..., dof) along +ĝ (so u_rep · g ≥ 0) from the normal components n (...,)."""
    mag = n.abs() if cfg.mode == "reflect" else n.clamp_min(0.0)
    return (mag + cfg.repulsion)[..., None] * g_hat


def reproject(u: torch.Tensor, g: torch.Tensor, fc: torch.Tensor | float, cfg: HeuristicConfig) -> torch.Tensor:
    """Equation (4): u* = (1 − f_c) u + f_c (u_τ + u_rep) for controls u (N, H, dof) rad/s².

    ``g`` (dof,) is ∂Γ_k̃/∂q at the current state, ``fc`` a scalar or a tensor broadcastable to (N, H).
    Only the first ``cfg.steps`` horizon steps are changed (all when None).
    """
    if u.ndim != 3 or g.shape != (u.shape[-1],):
        raise ValidationError(
            f"reproject: expected u (N, H, dof) and g (dof,), got {tuple(u.shape)} and {tuple(g.shape)}"
        )
    fc = torch.as_tensor(fc, dtype=u.dtype, device=u.device)
    steps = cfg.horizon_steps(u.shape[1])
    head = u[:, :steps]
    n, u_tau, g_hat = decompose(head, g)
    fcb = torch.broadcast_to(fc, u.shape[:2])[:, :steps, None]
    new = (1.0 - fcb) * head + fcb * (u_tau + repulsion(n, g_hat, cfg))
    if steps == u.shape[1]:
        return new
    return torch.cat([new, u[:, steps:]], dim=1)


def reproject_step(
    u: torch.Tensor,
    q: torch.Tensor,
    qd: torch.Tensor,
    q0: torch.Tensor,
    distance0: torch.Tensor | float,
    g: torch.Tensor,
    cfg: HeuristicConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Equation (4) at predicted states, for one horizon step of a rollout.

    ``u`` (N, dof) rad/s² are the controls applied from the predicted states ``q`` (N, dof) rad,
    ``qd`` (N, dof) rad/s. Γ_k̃ is linearized at the current state q0 (dof,) of the closest pair:
    d ≈ distance0 + g · (q − q0) (m), g = ∂Γ_k̃(q0, y_s̃)/∂q (dof,). f_c is evaluated per sample
    from that d and cos(q̇, g), so a sample is corrected where its own motion heads into the
    obstacle. Returns (u* (N, dof), f_c (N,)).
    """
    d = torch.as_tensor(distance0, dtype=u.dtype, device=u.device) + (q - q0) @ g
    fc = correction_coefficient(d, qd, g.expand_as(qd), cfg)
    n, u_tau, g_hat = decompose(u, g)
    f = fc[:, None]
    return (1.0 - f) * u + f * (u_tau + repulsion(n, g_hat, cfg)), fc
