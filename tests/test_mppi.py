"""MPPI core and the eq. (4) heuristic: projection maths, rollout, shift, convergence, avoidance.

The distance field is an analytic one: the robot as spheres along its links, placed with
BatchedFK, exact distances, gradients by autograd (checked against finite differences here).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
import torch

from idf.control.batched_fk import BatchedFK
from idf.control.mppi import CostConfig, Mppi, MppiConfig, resolve_device, rollout
from idf.control.provider import MinDistances
from idf.control.reprojection import (
    HeuristicConfig,
    closest_pair,
    correction_coefficient,
    decompose,
    proximity,
    repulsion,
    reproject,
    reproject_step,
)
from idf.errors import ConfigError, ValidationError
from idf.robot import load_robot

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
Q_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


class SphereRobotProvider:
    """Exact distance field of the robot modelled as spheres along each link.

    Link k carries ``per_link`` spheres of ``radius`` from its frame origin to the next link's
    origin (the last one to the end effector). Γ_k(q, y) = min_j ‖c_kj(q) − y‖ − radius.
    """

    def __init__(self, robot, radius: float = 0.06, per_link: int = 3):
        self.fk = BatchedFK(robot)
        self.frames = [robot.config.links[name][0] for name in robot.link_names]
        q = pin.neutral(robot.model)
        poses = [robot.frame_pose(q, f) for f in self.frames] + [robot.ee_pose(q)]
        local = []
        for k in range(len(self.frames)):
            nxt = (np.linalg.inv(poses[k]) @ poses[k + 1][:, 3])[:3]
            local.append([f * nxt for f in np.linspace(0.0, 1.0, per_link)])
        self.local = torch.tensor(np.array(local))  # (K, J, 3) in the link frames
        self.radius = radius

    def field(self, q: torch.Tensor, y: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """Γ − r for every configuration, link and point: (B, K, P)."""
        p, R = self.fk.frame_poses(q, self.frames)
        c = p[:, :, None, :] + (R @ self.local.to(q.dtype).transpose(1, 2)).transpose(2, 3)
        diff = c[:, :, :, None, :] - y[None, None, None]
        d = (diff * diff).sum(-1).amin(dim=2).clamp_min(1e-18).sqrt() - self.radius
        return d - r[None, None, :]

    def min_distances(self, q, points, radii=None, gradients=True) -> MinDistances:
        q = torch.as_tensor(np.asarray(q), dtype=torch.float64)
        y = torch.as_tensor(np.asarray(points), dtype=torch.float64)
        r = torch.zeros(len(y), dtype=torch.float64) if radii is None else torch.as_tensor(np.asarray(radii), dtype=torch.float64)
        with torch.no_grad():
            dmin, arg = self.field(q.float(), y.float(), r.float()).min(dim=2)
        grads = None
        if gradients:
            qg = q.clone().requires_grad_(True)
            d = self.field(qg, y, r)
            sel = torch.gather(d, 2, arg[:, :, None])[..., 0]
            dmin = sel.detach()
            rows = [torch.autograd.grad(sel[:, k].sum(), qg, retain_graph=True)[0] for k in range(sel.shape[1])]
            grads = torch.stack(rows, 1).numpy()
        return MinDistances(dmin.double().numpy(), arg.numpy().astype(np.int32), grads)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Small batched ops on a shared 2-core box: 2 intra-op threads are up to 40× slower when
    another process holds a core (measured), so these tests run torch single-threaded."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def robot():
    return load_robot("panda")


@pytest.fixture(scope="module")
def provider(robot):
    return SphereRobotProvider(robot)


def simulate(q, qd, a, dt, v_max):
    """The test's own double integrator (velocity limits, trapezoidal positions)."""
    qd_new = np.clip(qd + a * dt, -v_max, v_max)
    return q + 0.5 * (qd + qd_new) * dt, qd_new


# ----------------------------------------------------------------------------- the test field
def test_sphere_provider_gradients_match_finite_differences(provider):
    q = Q_HOME[None]
    pts, rad = np.array([[0.45, 0.1, 0.45], [0.2, -0.3, 0.6]]), np.array([0.05, 0.1])
    md = provider.min_distances(q, pts, rad)
    eps = 1e-6
    fd = np.zeros((md.distances.shape[1], 7))
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        hi = provider.min_distances(q + dq, pts, rad).distances
        lo = provider.min_distances(q - dq, pts, rad).distances
        fd[:, j] = (hi - lo)[0] / (2 * eps)
    np.testing.assert_allclose(md.gradients[0], fd, atol=1e-6)


# ----------------------------------------------------------------------------- eq. (4)
@pytest.mark.parametrize("mode", ["project", "reflect"])
def test_projection_is_orthogonal_and_repulsion_points_away(mode):
    cfg = HeuristicConfig(mode=mode)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        g = torch.randn(7, generator=gen, dtype=torch.float64) * torch.rand(1, generator=gen, dtype=torch.float64) * 3
        u = torch.randn(50, 7, generator=gen, dtype=torch.float64) * 4
        n, u_tau, g_hat = decompose(u, g)
        assert torch.allclose(u_tau @ g, torch.zeros(50, dtype=torch.float64), atol=1e-10)  # u_τ ⟂ g
        # against the textbook projection onto g: n = u·g/‖g‖, u_τ = u − (u·g/g·g) g
        assert torch.allclose(n, u @ g / g.norm(), atol=1e-10)
        assert torch.allclose(u_tau, u - (u @ g / (g @ g))[:, None] * g, atol=1e-10)
        assert torch.allclose(g_hat, g / g.norm(), atol=1e-12)
        assert torch.all(repulsion(n, g_hat, cfg) @ g >= 0)  # u_rep points to growing Γ


def test_correction_coefficient_range_and_far_field():
    cfg = HeuristicConfig()
    gen = torch.Generator().manual_seed(1)
    d = torch.rand(2000, generator=gen) * 0.6 - 0.1  # −0.1 .. 0.5 m
    qd = torch.randn(2000, 7, generator=gen) * torch.rand(2000, 1, generator=gen) * 2
    g = torch.randn(2000, 7, generator=gen)
    qd[:10] = 0.0  # at rest
    g[10:20] = 0.0  # vanishing gradient
    fc = correction_coefficient(d, qd, g, cfg)
    assert torch.all((fc >= 0) & (fc <= 1))
    assert torch.all(fc[d >= cfg.activation_distance] == 0)  # far from obstacles
    assert torch.all(fc[:20] == 0)  # at rest / no direction
    toward = ((qd * g).sum(-1) < 0) & (d < cfg.activation_distance) & (g.norm(dim=-1) > 0)
    assert torch.all(fc[toward] > 0) and torch.all(fc[(qd * g).sum(-1) > 0] == 0)
    # closer and more head-on → larger
    g1, v_in = torch.tensor([1.0, 0, 0, 0, 0, 0, 0]), torch.tensor([-1.0, 0.2, 0, 0, 0, 0, 0])
    vals = [float(correction_coefficient(torch.tensor(x), v_in, g1, cfg)) for x in (0.15, 0.1, 0.05, 0.0)]
    assert vals == sorted(vals) and vals[-1] == pytest.approx(0.98058, abs=1e-4)
    assert float(correction_coefficient(torch.tensor(0.0), -g1, g1, cfg)) == pytest.approx(1.0)
    assert float(correction_coefficient(torch.tensor(0.0), -g1, g1, replace(cfg, enabled=False))) == 0.0
    assert float(proximity(torch.tensor(cfg.full_distance), cfg)) == pytest.approx(1.0)
    rest = replace(cfg, rest_factor=0.5)  # δ = ½ sideways / at rest
    fc_rest = correction_coefficient(d, qd, g, rest)
    assert torch.all((fc_rest >= 0) & (fc_rest <= 1)) and torch.all(fc_rest[d >= cfg.activation_distance] == 0)
    assert float(correction_coefficient(torch.tensor(0.0), torch.zeros(7), g1, rest)) == pytest.approx(0.5)


@pytest.mark.parametrize("mode", ["project", "reflect"])
def test_reprojection_reduces_the_inward_component(mode):
    cfg = HeuristicConfig(mode=mode, repulsion=0.5, steps=10)
    gen = torch.Generator().manual_seed(2)
    g = torch.randn(7, generator=gen)
    u = torch.randn(40, 30, 7, generator=gen) * 3
    fc = 0.7
    new = reproject(u, g, fc, cfg)
    n_old, tau_old, g_hat = decompose(u[:, :10], g)
    n_new, tau_new, _ = decompose(new[:, :10], g)
    assert torch.allclose(tau_new, tau_old, atol=1e-5)  # the tangent part is kept
    inward = n_old < 0
    assert torch.all(n_new[inward] > n_old[inward])  # normal component into the obstacle reduced
    assert torch.all(n_new >= n_old)
    expect = n_old + fc * ((-n_old).clamp_min(0) * (2 if mode == "reflect" else 1) + cfg.repulsion)
    assert torch.allclose(n_new, expect, atol=1e-5)
    assert torch.equal(new[:, 10:], u[:, 10:])  # steps beyond cfg.steps untouched
    assert torch.allclose(reproject(u, g, 0.0, cfg), u)  # f_c = 0 is the identity
    with pytest.raises(ValidationError, match="reproject"):
        reproject(u[0], g, fc, cfg)


def test_reproject_step_at_predicted_states():
    """Per-sample f_c from the predicted q̇ and the linearized Γ: inward samples corrected, the
    tangent kept, samples moving away or predicted beyond d_act untouched."""
    cfg = HeuristicConfig(repulsion=0.3)
    gen = torch.Generator().manual_seed(3)
    g = torch.randn(7, generator=gen, dtype=torch.float64)
    g_hat = g / g.norm()
    q0 = torch.zeros(7, dtype=torch.float64)
    u = torch.randn(300, 7, generator=gen, dtype=torch.float64) * 3
    qd = torch.randn(300, 7, generator=gen, dtype=torch.float64)
    q = torch.randn(300, 7, generator=gen, dtype=torch.float64) * 0.05
    d0 = 0.05
    new, fc = reproject_step(u, q, qd, q0, d0, g, cfg)
    assert fc.shape == (300,) and torch.all((fc >= 0) & (fc <= 1))
    d = d0 + q @ g  # the linear prediction of Γ − r at the predicted states
    expect = correction_coefficient(d, qd, g.expand_as(qd), cfg)
    assert torch.allclose(fc, expect)
    n_old, tau_old, _ = decompose(u, g)
    n_new, tau_new, _ = decompose(new, g)
    assert torch.allclose(tau_new, tau_old, atol=1e-10)  # u_τ kept: the change is along g only
    assert torch.allclose(n_new, n_old + fc * ((-n_old).clamp_min(0) + cfg.repulsion), atol=1e-10)
    away = (qd @ g) > 0
    assert away.any() and torch.equal(new[away], u[away])  # moving away: f_c = 0
    far_new, far_fc = reproject_step(u, q, qd, q0, cfg.activation_distance + 1.0, g, cfg)
    assert torch.all(far_fc == 0) and torch.equal(far_new, u)
    head_on = -g_hat.expand(300, 7)  # all moving straight in, at d ≤ d_full: f_c = f_max = 1
    _, fc1 = reproject_step(u, q0.expand(300, 7), head_on, q0, 0.0, g, cfg)
    assert torch.allclose(fc1, torch.ones(300, dtype=torch.float64))


@pytest.mark.parametrize("device", DEVICES)
def test_rollout_correction_hook_applies_and_records_controls(device):
    dt = torch.full((6,), 0.05, device=device)
    q0, qd0 = torch.zeros(7, device=device), torch.zeros(7, device=device)
    u = torch.randn(4, 6, 7, generator=torch.Generator().manual_seed(0)).to(device)
    vmax = torch.full((7,), 2.0, device=device)
    seen = []

    def halve(h, q, v, u_h):
        seen.append((h, q.shape, v.shape))
        return 0.5 * u_h

    u_hooked = u.clone()
    q1, qd1 = rollout(q0, qd0, u_hooked, dt, vmax, halve)
    assert [s[0] for s in seen] == list(range(6)) and seen[0][1] == (4, 7)
    assert torch.allclose(u_hooked, 0.5 * u)  # the applied controls are written back
    q2, qd2 = rollout(q0, qd0, 0.5 * u, dt, vmax)
    assert torch.allclose(q1, q2) and torch.allclose(qd1, qd2)


def test_closest_pair_picks_min_link_and_obstacle():
    md = MinDistances(
        distances=np.array([[0.3, 0.05, 0.2]]),
        argmin=np.array([[0, 2, 1]], np.int32),
        gradients=np.arange(21, dtype=float).reshape(1, 3, 7),
    )
    cp = closest_pair(md)
    assert (cp.link, cp.obstacle, cp.distance) == (1, 2, 0.05)
    np.testing.assert_array_equal(cp.gradient, np.arange(7, 14))
    with pytest.raises(ValidationError, match="gradients"):
        closest_pair(MinDistances(md.distances, md.argmin, None))


def test_mppi_and_cost_configs_refuse_non_finite_values_and_unbounded_sizes():
    """NaN passes every `x <= 0` check: each knob that shapes a command must be finite (a NaN
    temperature gave NaN commands), and N·H is bounded (10^8 particles exhausted the memory)."""
    nan, inf = float("nan"), float("inf")
    for name in ("temperature", "dt", "control_dt", "max_acceleration", "min_std", "init_std", "max_std",
                 "precision_std", "precision_radius"):
        for bad in (nan, inf):
            with pytest.raises(ConfigError, match=f"^{name}: "):
                MppiConfig(**{name: bad})
    for name in ("collision", "position", "terminal_velocity", "collision_margin"):
        for bad in (nan, inf):
            with pytest.raises(ConfigError, match=f"cost.{name}: "):
                CostConfig(**{name: bad})
    for name in ("repulsion", "direction_exponent", "activation_distance"):
        with pytest.raises(ConfigError, match=f"heuristic.{name}: nan"):
            HeuristicConfig(**{name: nan})
    for n, h in ((10**8, 30), (500, 10**8)):
        with pytest.raises(ConfigError, match="particles · horizon ≤ 2097152"):
            MppiConfig(particles=n, horizon=h)
    for bad in (-1, 2**63, 10**23, True, 1.5):
        with pytest.raises(ConfigError, match="seed: "):
            MppiConfig(seed=bad)
    MppiConfig(particles=2048, horizon=1024, seed=2**63 - 1)  # the largest accepted


def test_heuristic_config_is_validated():
    with pytest.raises(ConfigError, match="mode"):
        HeuristicConfig(mode="bounce")
    with pytest.raises(ConfigError, match="activation_distance"):
        HeuristicConfig(activation_distance=0.01, full_distance=0.03)
    with pytest.raises(ConfigError, match="max_correction"):
        HeuristicConfig(max_correction=1.5)
    with pytest.raises(ConfigError, match="evaluation"):
        HeuristicConfig(evaluation="future")
    with pytest.raises(ConfigError, match="fraction"):
        HeuristicConfig(fraction=1.2)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ConfigError, match="lookahead"):
            HeuristicConfig(lookahead=bad)


# ----------------------------------------------------------------------------- dynamics, policy
@pytest.mark.parametrize("device", DEVICES)
def test_rollout_is_a_double_integrator_with_velocity_limits(device):
    dt = torch.full((20,), 0.05, dtype=torch.float64, device=device)
    q0 = torch.linspace(-1, 1, 7, dtype=torch.float64, device=device)
    qd0 = torch.linspace(0.3, -0.3, 7, dtype=torch.float64, device=device)
    a = torch.linspace(-2, 2, 7, dtype=torch.float64, device=device)
    u = a.expand(3, 20, 7)
    big = torch.full((7,), 100.0, dtype=torch.float64, device=device)
    q, qd = rollout(q0, qd0, u, dt, big)
    t = torch.cumsum(dt, 0)[:, None]
    assert torch.allclose(q[1], q0 + qd0 * t + 0.5 * a * t**2, atol=1e-12)  # exact for constant a
    assert torch.allclose(qd[2], qd0 + a * t, atol=1e-12)
    vmax = torch.full((7,), 0.5, dtype=torch.float64, device=device)
    _, qd = rollout(q0, qd0, u, dt, vmax)
    assert torch.all(qd.abs() <= 0.5 + 1e-12)
    sat = a.abs() > 1.0  # these reach the limit within the 1 s horizon and stay there
    assert torch.allclose(qd[0, -1, sat].abs(), vmax[sat])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["plain", "project", "reflect-steps-fraction", "no-brake"])
def test_warp_sample_rollout_equals_the_torch_path(robot, device, case):
    """The one-launch Warp particles + eq. (4) + clamp + rollout (the default on CUDA) against the
    torch path (Mppi._sample, reprojection.reproject, the clamp, the reference rollout loop): random
    policy statistics and a fast initial velocity, so accelerations clamp, the brake acts and
    velocities saturate; a growing step schedule."""
    from idf.control.reprojection import HeuristicConfig
    from idf.control.rollout_warp import Reprojection, sample_rollout_warp

    hc = {"plain": HeuristicConfig(), "project": HeuristicConfig(repulsion=0.3),
          "reflect-steps-fraction": HeuristicConfig(mode="reflect", steps=7, fraction=0.5, repulsion=0.5),
          "no-brake": HeuristicConfig()}[case]  # fmt: skip
    cfg = MppiConfig(particles=101, horizon=30, dt=0.02, base_ratio=0.5, max_dt=0.2, null_fraction=0.05,
                     brake_particle=case != "no-brake", rollout_impl="torch", heuristic=hc)  # fmt: skip
    m = Mppi(robot, config=cfg, device=device)
    g = torch.Generator().manual_seed(4)
    m.mean = (torch.randn(30, 7, generator=g) * 3.0).to(m.device)
    m.std = (torch.rand(30, 7, generator=g) * 2.0 + 0.1).to(m.device)
    q0 = torch.linspace(-1, 1, 7).to(m.device)
    qd0 = torch.tensor([2.0, -1.5, 1.0, -2.0, 0.0, 2.4, -0.5]).to(m.device)
    eps = m._eps()
    u_ref = m._sample(qd0, eps)
    rep = None
    if case != "plain":
        grad = torch.tensor([0.3, -0.2, 0.5, 0.1, -0.4, 0.2, 0.05])
        rows = m._reprojected_rows()
        steps = 30 if hc.steps is None else hc.steps
        rep = Reprojection((grad / grad.norm()).to(m.device), 0.7, rows.start, steps, hc.mode == "reflect", hc.repulsion)
        u_ref[rows] = reproject(u_ref[rows], grad.to(m.device), 0.7, hc)
    u_ref = torch.maximum(torch.minimum(u_ref, m.a_max), -m.a_max)
    q_ref, v_ref = rollout(q0, qd0, u_ref.clone(), m.dt, m.v_max)
    u, q, v = sample_rollout_warp(q0, qd0, m.mean, m.std, eps, m.a_max, m.t_start, m.dt, m.v_max,
                                  brake=cfg.brake_particle, first_sampled=m._first_sampled, reprojection=rep)
    assert u.shape == q.shape == v.shape == (101, 30, 7) and q.device == eps.device
    assert (u_ref.abs() >= m.a_max - 1e-6).any() and (v_ref.abs() >= m.v_max - 1e-6).any()  # limits active
    assert torch.allclose(u, u_ref, atol=1e-5, rtol=1e-6)
    assert torch.allclose(v, v_ref, atol=1e-5, rtol=0) and torch.allclose(q, q_ref, atol=1e-5, rtol=0)
    assert torch.equal(u[0], torch.maximum(torch.minimum(m.mean, m.a_max), -m.a_max))
    if rep is not None:  # the check can fail: eq. (4) changed the reprojected rows only
        assert not torch.allclose(u[rep.first_row:, :rep.steps], (m.mean + m.std * eps)[rep.first_row:, :rep.steps]
                                  .clamp(-5, 5), atol=1e-3)  # fmt: skip
        assert torch.allclose(u[: rep.first_row], u_ref[: rep.first_row])
    assert not torch.allclose(q[:, 1:], q_ref[:, :-1], atol=1e-3)  # steps differ
    with pytest.raises(ConfigError, match="rollout_impl"):
        MppiConfig(rollout_impl="numba")
    with pytest.raises(ConfigError, match="self_distance_impl"):
        MppiConfig(self_distance_impl="bvh")


def test_step_durations_and_shift(robot):
    storm = MppiConfig(horizon=30, dt=0.02, base_ratio=0.5, max_dt=0.2).step_durations()
    assert storm.shape == (30,) and np.allclose(storm[:15], 0.02) and storm[-1] == pytest.approx(0.2)
    assert np.all(np.diff(storm) >= -1e-12) and storm.sum() == pytest.approx(2.04)
    cfg = MppiConfig(particles=8, horizon=5, dt=0.05)
    m = Mppi(robot, config=cfg)
    m.mean = torch.arange(5, dtype=torch.float32)[:, None].repeat(1, 7)
    m.shift(0.05)  # one step exactly
    assert torch.allclose(m.mean[:, 0], torch.tensor([1.0, 2, 3, 4, 4]))
    m.shift(0.025)  # half a step: linear interpolation
    assert torch.allclose(m.mean[:, 0], torch.tensor([1.5, 2.5, 3.5, 4.0, 4.0]))
    m2 = Mppi(robot, config=replace(cfg, shift="zero"))
    m2.mean = torch.ones(5, 7)
    m2.shift(0.1)
    assert torch.allclose(m2.mean[:, 0], torch.tensor([1.0, 1, 1, 0, 0]))


def test_fixed_samples_reuse_the_noise_and_reset_reseeds_it(robot):
    """STORM's fixed_samples: u − μ = σ ⊙ ε with the same ε every iteration; reset re-seeds the
    generator, so the ε after it is a fresh controller's (the same seed's); by default every
    iteration draws new noise."""
    cfg = MppiConfig(particles=16, horizon=6, brake_particle=False, null_fraction=0.0)
    qd0 = torch.zeros(7)
    fixed = Mppi(robot, config=replace(cfg, fixed_samples=True))
    a = fixed._sample(qd0)
    fixed.mean, fixed.std = fixed.mean + 0.5, fixed.std * 2.0
    b = fixed._sample(qd0)
    assert torch.allclose((b - fixed.mean) / fixed.std, a / cfg.init_std, atol=1e-5)
    assert torch.allclose(b[0], fixed.mean[0]) and not torch.allclose(a[1:], 0 * a[1:])
    fixed.reset()
    assert torch.allclose(fixed._sample(qd0), a)
    fresh = Mppi(robot, config=cfg)
    assert torch.allclose(fresh._sample(qd0), a)  # same seed, same first draw
    assert not torch.allclose(fresh._sample(qd0), a)


@pytest.mark.parametrize("device", DEVICES)
def test_mppi_converges_on_an_obstacle_free_reach(robot, device):
    """EE within 2 cm (and 0.1 rad) of a reachable goal in ≤ 200 iterations of 20 ms."""
    goal = robot.ee_pose(Q_HOME + np.array([0.6, 0.3, -0.3, 0.5, 0.2, -0.2, 0.3]))
    m = Mppi(robot, config=MppiConfig(), device=device)
    q, qd = Q_HOME.copy(), np.zeros(7)
    start = np.linalg.norm(robot.ee_pose(q)[:3, 3] - goal[:3, 3])
    reached = None
    for it in range(200):
        step = m.step(q, qd, goal, elapsed=0.02)
        assert np.all(np.abs(step.action) <= m.a_max.cpu().numpy() + 1e-6)
        q, qd = simulate(q, qd, step.action, 0.02, robot.velocity_limits)
        T = robot.ee_pose(q)
        err = np.linalg.norm(T[:3, 3] - goal[:3, 3])
        ang = np.arccos(np.clip((np.trace(goal[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1))
        if err < 0.02 and ang < 0.1:
            reached = it + 1
            break
    assert start > 0.15 and reached is not None, f"not reached: {err:.3f} m, {ang:.3f} rad"
    assert set(step.timing) >= {"sampling", "rollout", "fk", "collision", "cost", "update", "total"}
    assert step.fc == 0.0 and step.closest is None and step.min_rollout_distance == np.inf


@pytest.mark.parametrize("evaluation,impl", [("current", "torch"), ("current", "warp"), ("rollout", "torch")])
def test_heuristic_reprojects_the_samples_moving_into_an_obstacle(robot, provider, evaluation, impl):
    """Same seed with the heuristic on and off: inward normal components shrink, f_c > 0; the
    nominal particles (the mean first) and, with ``fraction`` < 1, the remaining samples are left
    as sampled."""
    q, qd = Q_HOME.copy(), np.zeros(7)
    p_ee = robot.ee_pose(q)[:3, 3]
    obstacle, radius = p_ee + np.array([0.0, 0.12, 0.0]), np.array([0.03])
    md = provider.min_distances(q[None], obstacle[None], radius)
    cp = closest_pair(md)
    qd = -0.5 * cp.gradient / np.linalg.norm(cp.gradient)  # moving straight into it
    goal = robot.ee_pose(Q_HOME + 0.3)
    cfg = MppiConfig(particles=64, horizon=10, rollout_impl=impl)  # warp: the one-launch path
    runs = {}
    for on in (False, True):
        heur = HeuristicConfig(enabled=on, evaluation=evaluation, fraction=0.5 if evaluation == "rollout" else 1.0)
        m = Mppi(robot, provider, replace(cfg, heuristic=heur))
        m.mean[:] = torch.as_tensor(-cp.gradient / np.linalg.norm(cp.gradient), dtype=torch.float32)  # plan: into it
        step = m.step(q, qd, goal, obstacle[None], radius)
        runs[on] = (step, m.last_controls.double())
    step_on = runs[True][0]
    assert 0 < step_on.fc <= 1 and step_on.closest.link == cp.link and runs[False][0].fc == 0.0
    assert 0 < step_on.fc_mean <= 1
    g = torch.tensor(cp.gradient)
    u_off, u_on = runs[False][1], runs[True][1]
    # the nominal particles (mean, brake, coasting) and, with fraction < 1, the first of the
    # others are never changed
    nominal = 1 + int(cfg.brake_particle) + int(cfg.null_fraction * 64)
    kept = 64 - round((0.5 if evaluation == "rollout" else 1.0) * (64 - nominal))
    assert nominal >= 2 and torch.equal(u_on[:kept], u_off[:kept])
    u_off, u_on = u_off[kept:], u_on[kept:]
    if evaluation == "rollout":
        n_off, _, _ = decompose(u_off[:, 0], g)  # step 0: every sample moves straight in
        n_on, _, _ = decompose(u_on[:, 0], g)
    else:
        n_off, _, _ = decompose(u_off, g)
        n_on, _, _ = decompose(u_on, g)
    inward = n_off < -0.1
    assert inward.sum() > 10
    assert torch.all(n_on[inward] > n_off[inward])


def test_lookahead_gate_acts_at_rest_when_the_plan_heads_into_an_obstacle(robot, provider):
    """At rest the paper's gate (cos of q̇ and ∇Γ) gives f_c = 0; with ``lookahead`` τ it gates on
    q̇ + τ μ₀, the velocity the plan heads for: f_c > 0 when μ₀ points into the obstacle (equal to
    the coefficient of that velocity) and 0 again when it points away."""
    q = Q_HOME.copy()
    p_ee = robot.ee_pose(q)[:3, 3]
    obstacle, radius = p_ee + np.array([0.0, 0.12, 0.0]), np.array([0.03])
    cp = closest_pair(provider.min_distances(q[None], obstacle[None], radius))
    g_hat = cp.gradient / np.linalg.norm(cp.gradient)
    goal = robot.ee_pose(Q_HOME + 0.3)
    cfg = MppiConfig(particles=32, horizon=8)
    fcs = {}
    for tau, sign in ((0.0, -1.0), (0.3, -1.0), (0.3, 1.0)):
        m = Mppi(robot, provider, replace(cfg, heuristic=HeuristicConfig(lookahead=tau)))
        m.mean[:] = torch.as_tensor(sign * 2.0 * g_hat, dtype=torch.float32)  # rad/s², into (−) or away (+)
        fcs[tau, sign] = m.step(q, np.zeros(7), goal, obstacle[None], radius).fc
    expect = correction_coefficient(torch.tensor(cp.distance), torch.as_tensor(-0.6 * g_hat), torch.as_tensor(cp.gradient),
                                    HeuristicConfig())
    assert fcs[0.0, -1.0] == 0.0 and fcs[0.3, 1.0] == 0.0
    assert 0 < fcs[0.3, -1.0] == pytest.approx(float(expect), rel=1e-5)


def test_mppi_avoids_an_obstacle_on_the_way(robot, provider):
    """A sphere across the straight path: reached without touching it (exact field)."""
    goal = robot.ee_pose(Q_HOME + np.array([1.1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
    obstacle = 0.5 * (robot.ee_pose(Q_HOME)[:3, 3] + goal[:3, 3])[None]
    radius = np.array([0.08])
    path = np.linspace(Q_HOME, Q_HOME + np.array([1.1, 0, 0, 0.1, 0, 0, 0]), 30)
    assert provider.min_distances(path, obstacle, radius, gradients=False).distances.min() < 0
    m = Mppi(robot, provider, MppiConfig(particles=200, horizon=20))
    q, qd = Q_HOME.copy(), np.zeros(7)
    clearance, reached = np.inf, None
    for it in range(250):
        step = m.step(q, qd, goal, obstacle, radius, elapsed=0.02)
        q, qd = simulate(q, qd, step.action, 0.02, robot.velocity_limits)
        clearance = min(clearance, provider.min_distances(q[None], obstacle, radius, False).distances.min())
        if np.linalg.norm(robot.ee_pose(q)[:3, 3] - goal[:3, 3]) < 0.03:
            reached = it + 1
            break
    assert reached is not None and clearance > 0.0, (reached, clearance)


def test_overlapped_query_gives_the_same_step_as_the_serial_one(robot, provider):
    """The rollout query on the worker thread, with the distance-free costs computed meanwhile,
    gives the same plan as the query run in line: the same actions and per-term costs step by
    step, with the collision term in play (an obstacle within the margin of the best rollout)."""
    goal = robot.ee_pose(Q_HOME + np.array([1.1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0]))
    obstacle = 0.5 * (robot.ee_pose(Q_HOME)[:3, 3] + goal[:3, 3])[None]
    radius = np.array([0.08])
    runs = []
    for overlap in (True, False):
        m = Mppi(robot, provider, MppiConfig(particles=64, horizon=20, seed=3, overlap_query=overlap))
        q, qd, steps = Q_HOME.copy(), np.zeros(7), []
        for _ in range(12):
            step = m.step(q, qd, goal, obstacle, radius, elapsed=0.02)
            steps.append(step)
            q, qd = simulate(q, qd, step.action, 0.02, robot.velocity_limits)
        m.close()
        runs.append(steps)
    assert max(s.best_terms["collision"] for s in runs[0]) > 0
    for a, b in zip(*runs):
        np.testing.assert_allclose(a.action, b.action, rtol=1e-5, atol=1e-6)
        assert a.best_terms.keys() == b.best_terms.keys()
        np.testing.assert_allclose(list(a.best_terms.values()), list(b.best_terms.values()), rtol=1e-5, atol=1e-7)


def test_obstacle_prediction_queries_each_step_against_the_moved_sphere(robot, provider):
    """With obstacle_prediction τ, the state after step h (time t_h) is checked against the sphere
    at p + v·min(t_h, τ): one query per distinct predicted time, and each state's distances come
    back at its own (n, h) place. Static inputs (τ = 0, no or zero velocities) keep the single query."""
    seen = []

    class Recording:  # distances = the state's first joint angle on every link: says whose row it is
        def min_distances(self, q, points, radii=None, gradients=True):
            q = np.asarray(q, np.float64)
            seen.append((q.copy(), np.asarray(points, np.float64).copy()))
            return MinDistances(np.repeat(q[:, :1], 9, 1), np.zeros((len(q), 9), np.int32), None)

    p0, v = np.array([[0.45, 0.0, 0.45]]), np.array([[0.0, -0.4, 0.2]])
    radius = np.array([0.05])
    off = HeuristicConfig(enabled=False)
    cfg = MppiConfig(particles=16, horizon=10, dt=0.05, obstacle_prediction=0.2, overlap_query=False, heuristic=off)
    m = Mppi(robot, Recording(), cfg)
    assert [round(t, 9) for t, _ in m.prediction_groups] == [0.05, 0.1, 0.15, 0.2]
    assert [s.tolist() for _, s in m.prediction_groups] == [[0], [1], [2], list(range(3, 10))]
    flat = robot.random_configurations(16 * 10, np.random.default_rng(1)).astype(np.float32)
    md, _, _ = m._submit(flat, p0.astype(np.float32), radius.astype(np.float32), velocities=v)()
    assert len(seen) == 4
    states = flat.reshape(16, 10, 7)
    for (t, steps), (qs, pts) in zip(m.prediction_groups, seen):
        np.testing.assert_allclose(pts, p0 + v * t, atol=1e-6)
        np.testing.assert_array_equal(qs, states[:, steps].reshape(-1, 7))
    np.testing.assert_array_equal(md.distances[:, 0], flat[:, 0])  # every row back in its place
    seen.clear()  # a whole step: the same four queries
    m.step(Q_HOME, np.zeros(7), robot.ee_pose(Q_HOME), p0, radius, velocities=v)
    assert len(seen) == 4 and all(len(qs) == 16 * len(s) for (qs, _), (_, s) in zip(seen, m.prediction_groups))
    for kwargs, velocities in [({"obstacle_prediction": 0.0}, v), ({}, None), ({}, np.zeros((1, 3)))]:
        seen.clear()
        cfg2 = replace(cfg, **kwargs)
        Mppi(robot, Recording(), cfg2).step(Q_HOME, np.zeros(7), robot.ee_pose(Q_HOME), p0, radius,
                                             velocities=velocities)
        assert len(seen) == 1 and np.allclose(seen[0][1], p0)
    for bad in (np.zeros((2, 3)), np.full((1, 3), np.nan)):
        with pytest.raises(ValidationError, match="velocities"):
            m.step(Q_HOME, np.zeros(7), robot.ee_pose(Q_HOME), p0, radius, velocities=bad)
    with pytest.raises(ConfigError, match="obstacle_prediction"):
        MppiConfig(obstacle_prediction=-0.1)

    class Batched(Recording):  # a provider that takes every group at once gets one call
        def min_distance_values_many(self, groups, radii=None):
            batches.append(len(groups))
            return [self.min_distances(q, pts, radii, False).distances for q, pts in groups]

    batches, seen[:] = [], []
    md2, _, _ = Mppi(robot, Batched(), cfg)._submit(flat, p0.astype(np.float32), radius.astype(np.float32),
                                                     velocities=v)()
    assert batches == [4] and len(seen) == 4
    np.testing.assert_array_equal(md2.distances, md.distances)


def test_rollout_queries_stay_within_the_joint_limits(robot, provider):
    """Long rollouts from a state racing at a joint limit overshoot it; the distance queries (which
    a server refuses outside the limits) are clamped to them, and the step still succeeds."""
    seen = []

    class Recording:
        def min_distances(self, q, points, radii=None, gradients=True):
            seen.append(np.asarray(q, np.float64).copy())
            return provider.min_distances(q, points, radii, gradients)

    q = Q_HOME.copy()
    q[3] = robot.lower[3] + 0.01
    qd = np.zeros(7)
    qd[3] = -0.9 * robot.velocity_limits[3]
    m = Mppi(robot, Recording(), MppiConfig(particles=64, horizon=30, rollout_impl="warp"))  # both paths clamp
    obstacle, radius = np.array([[0.5, 0.0, 0.3]]), np.array([0.05])
    for _ in range(3):
        m.step(q, qd, robot.ee_pose(Q_HOME), obstacle, radius, elapsed=0.01)
    qs = np.concatenate(seen)
    assert len(qs) >= 3 * 64 * 30
    assert np.all(qs >= robot.lower - 1e-6) and np.all(qs <= robot.upper + 1e-6)
    assert np.isclose(qs[:, 3].min(), robot.lower[3], atol=1e-6)  # without the clamp: below it


def test_inputs_and_config_are_validated(robot, provider):
    m = Mppi(robot, config=MppiConfig(particles=8, horizon=4))
    goal = robot.ee_pose(Q_HOME)
    with pytest.raises(ValidationError, match=r"qd: expected shape \(7\)"):
        m.step(Q_HOME, np.zeros(6), goal)
    with pytest.raises(ValidationError, match="goal.rotation"):
        m.step(Q_HOME, np.zeros(7), np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValidationError, match="q: expected finite"):
        m.step(np.full(7, np.nan), np.zeros(7), goal)
    with pytest.raises(ConfigError, match="distance provider"):
        m.step(Q_HOME, np.zeros(7), goal, np.zeros((1, 3)), np.ones(1))
    m2 = Mppi(robot, provider, MppiConfig(particles=8, horizon=4))
    with pytest.raises(ValidationError, match="radii"):
        m2.step(Q_HOME, np.zeros(7), goal, np.zeros((1, 3)), -np.ones(1))
    with pytest.raises(ConfigError, match="particles"):
        MppiConfig(particles=1)
    with pytest.raises(ConfigError, match="step_size_mean"):
        MppiConfig(step_size_mean=1.5)
    with pytest.raises(ConfigError, match="cost.discount"):
        CostConfig(discount=0.0)
    with pytest.raises(ConfigError, match="device"):
        resolve_device("tpu")


# ----------------------------------------------------------------------------- the service shell
class FlakyProvider:
    """Wraps a provider; raises the protocol's UnavailableError while ``down``."""

    def __init__(self, inner):
        self.inner, self.down, self.calls = inner, False, 0

    def min_distances(self, q, points, radii=None, gradients=True):
        from protocol.errors import UnavailableError

        self.calls += 1
        if self.down:
            raise UnavailableError("no distance server")
        return self.inner.min_distances(q, points, radii, gradients)


def test_service_message_handling(robot, provider):
    """MppiController: stale state, idle, goal, obstacles, IDF outage and recovery, stamps."""
    from protocol import Goal, JointState, ObstacleSet, Spheres
    from services.controller.mppi import MppiController, MppiServiceConfig

    import io
    import json

    flaky = FlakyProvider(provider)
    cfg = MppiServiceConfig(device="cpu", mppi=MppiConfig(particles=32, horizon=8))
    log = io.StringIO()
    ctrl = MppiController(robot, cfg, flaky, iteration_log=log)
    ctrl.warmup(1)
    qd = np.full(7, 0.4)

    def state(t_ms, seq):
        return JointState(positions=Q_HOME, velocities=qd, stamp_ns=int(t_ms * 1e6), sequence=seq)

    cmd = ctrl.tick(None, False, None)  # no state yet
    assert cmd.mode == "velocity" and not cmd.values.any() and ctrl.safe.active == {"state_stale"}
    cmd = ctrl.tick(state(0, 1), True, None)  # no goal: stand still, not a safe stop
    assert cmd.mode == "velocity" and not cmd.values.any() and not ctrl.safe.stopped

    ee = robot.ee_pose(Q_HOME)[:3, 3]
    ctrl.set_goal(Goal(position=ee + np.array([0.0, 0.2, -0.1]), position_only=True))
    assert ctrl.goal is not None and ctrl.goal.rotation is None
    obstacles = ObstacleSet(spheres=Spheres(centers=[ee + np.array([0.0, 0.1, 0.0])], radii=[0.03]))
    cmd = ctrl.tick(state(20, 2), True, obstacles)
    assert cmd.mode == "acceleration" and np.all(np.abs(cmd.values) <= ctrl.a_max + 1e-9)
    assert ctrl.counts["iterations"] == 1 and ctrl.counts["policy_restarts"] == 1
    assert flaky.calls == 2  # the current state (heuristic, gradients) and the N·H rollout states
    ctrl.tick(state(40, 3), True, obstacles)
    assert ctrl.counts["policy_restarts"] == 1  # consecutive stamps: shifted, not restarted

    flaky.down = True
    cmd = ctrl.tick(state(60, 4), True, obstacles)
    assert cmd.mode == "velocity" and not cmd.values.any() and ctrl.safe.active == {"idf_unavailable"}
    assert "no distance server" in ctrl.last_idf_error and ctrl.counts["idf_errors"] == 1
    flaky.down = False
    ctrl.tick(state(80, 5), True, obstacles)
    assert not ctrl.safe.stopped and ctrl.counts["policy_restarts"] == 2 and ctrl.safe.stops == 2
    ctrl.tick(state(80, 5), True, obstacles)  # the same state again (iteration faster than the states)
    assert ctrl.counts["policy_restarts"] == 2 and ctrl.mppi.iteration == 2  # kept, not restarted
    ctrl.tick(state(10, 6), True, obstacles)  # time went back (a reset): policy restarted
    assert ctrl.counts["policy_restarts"] == 3
    ctrl.tick(state(10, 61), True, obstacles)  # a new state at the same instant (a reset to t = 10 ms)
    assert ctrl.counts["policy_restarts"] == 4 and ctrl.mppi.iteration == 1
    cmd = ctrl.tick(state(30, 7), True, obstacles, obstacles_fresh=False)
    assert cmd.mode == "velocity" and not cmd.values.any() and ctrl.safe.active == {"obstacles_stale"}
    ctrl.set_goal(_bad_goal())
    assert ctrl.counts["bad_goals"] == 1 and ctrl.goal is not None  # the previous goal is kept

    rep = ctrl.report()
    assert {"mppi.rollout", "mppi.fk", "mppi.collision", "mppi.update", "idf_query"} <= set(rep["stages"])
    # eq. (4) ran on every iteration that reached the rollout (obstacles within reach)
    its = ctrl.counts["iterations"]
    assert its >= 3 and ctrl.counts["heuristic_active"] == its and rep["heuristic"]["active_fraction"] == 1.0
    assert 0.0 < rep["heuristic"]["mean_fc"] <= 1.0 and rep["safe_stop"]["stops"] == 3
    own = rep["self_collision"]  # the plans' sphere bound at Q_HOME's neighbourhood: clear, finite
    assert own["enabled"] and own["weight"] > 0 and 0.0 < own["min_plan_sphere_distance_m"] < 1.0
    lines = [json.loads(x) for x in log.getvalue().splitlines()]
    assert len(lines) == its and min(x["plan_self_distance_m"] for x in lines) == own["min_plan_sphere_distance_m"]
    json_safe = json.dumps(rep, default=float)
    assert "idf_unavailable" in json_safe
    ctrl.close()


def test_service_safe_stop_never_reverses_a_stopped_robot(robot):
    """A stalled distance server: every iteration waits --idf-timeout, then fails. The simulator
    holds each command until the next (its watchdog: 0.1 s) and brakes on its own meanwhile; the
    safe-stop command must not then drive the stopped robot backwards."""
    from protocol import Goal, JointState, ObstacleSet, Spheres
    from protocol.errors import RequestTimeoutError
    from idf.sim.integrator import IntegratorConfig, JointIntegrator, JointLimits
    from services.controller.mppi import MppiController, MppiServiceConfig

    class Stalled:
        def min_distances(self, *args, **kwargs):
            raise RequestTimeoutError("no reply")

    cfg = MppiServiceConfig(device="cpu", mppi=MppiConfig(particles=16, horizon=4))
    ctrl = MppiController(robot, cfg, Stalled())
    sim = JointIntegrator(JointLimits.of_robot(robot), IntegratorConfig(1e-3, 0.1))
    sim.reset(Q_HOME, np.full(7, 0.1))
    sim.command("acceleration", np.zeros(7))
    ee = robot.ee_pose(Q_HOME)[:3, 3]
    ctrl.set_goal(Goal(position=ee + np.array([0.0, 0.2, -0.1]), position_only=True))
    obstacles = ObstacleSet(spheres=Spheres(centers=[ee + 0.3], radii=[0.05]))
    lowest = np.inf
    for k in range(4):
        st = JointState(positions=sim.q.copy(), velocities=sim.qd.copy(), stamp_ns=int(sim.t * 1e9), sequence=k + 1)
        cmd = ctrl.tick(st, True, obstacles)
        for _ in range(int(cfg.idf_timeout_s / 1e-3)):  # the sim runs on while the query waits
            sim.step()
            lowest = min(lowest, sim.qd.min())
        sim.command(cmd.mode, cmd.values)
    for _ in range(200):
        sim.step()
        lowest = min(lowest, sim.qd.min())
    assert ctrl.safe.active == {"idf_unavailable"}
    assert lowest >= -1e-9  # it only ever braked: no joint reversed
    ctrl.close()


def test_service_predicts_moving_spheres_when_asked(robot, provider):
    """MppiController with --obstacle-prediction: a sphere message with velocities gives the core
    one rollout query per predicted time, against the moved sphere; without, the single query."""
    from protocol import Goal, JointState, ObstacleSet, Spheres
    from services.controller.mppi import MppiController, MppiServiceConfig

    calls = []

    class Recording:
        def min_distances(self, q, points, radii=None, gradients=True):
            if not gradients:
                calls.append(np.asarray(points, np.float64).copy())
            return provider.min_distances(q, points, radii, gradients)

    ee = robot.ee_pose(Q_HOME)[:3, 3]
    c, v = ee + np.array([0.0, 0.15, 0.0]), np.array([0.0, -0.5, 0.0])
    msg = ObstacleSet(spheres=Spheres(centers=[c], radii=[0.03], velocities=[v]))
    for tau, want in ((0.1, [c + v * 0.05, c + v * 0.1]), (0.0, [c])):
        calls.clear()
        mppi = MppiConfig(particles=16, horizon=6, dt=0.05, obstacle_prediction=tau, overlap_query=False)
        ctrl = MppiController(robot, MppiServiceConfig(device="cpu", mppi=mppi), Recording())
        ctrl.set_goal(Goal(position=ee + np.array([0.0, 0.2, -0.1]), position_only=True))
        state = JointState(positions=Q_HOME, velocities=np.zeros(7), stamp_ns=1, sequence=1)
        assert ctrl.tick(state, True, msg).mode == "acceleration"
        assert len(calls) == len(want)
        for got, w in zip(calls, want):
            np.testing.assert_allclose(got, w[None], atol=1e-6)
        ctrl.close()


def _bad_goal():
    """A Goal-like message whose quaternion the core refuses (the protocol validates real ones)."""
    from types import SimpleNamespace

    return SimpleNamespace(position=np.zeros(3), quaternion_xyzw=np.zeros(4), position_only=False,
                           position_tolerance_m=0.0, orientation_tolerance_rad=0.0)


def test_service_flags_build_the_config():
    import argparse

    from protocol.zenoh_config import add_zenoh_args
    from services.controller.mppi import add_mppi_args, config_from_args

    p = argparse.ArgumentParser()
    add_mppi_args(p)
    add_zenoh_args(p)
    args = p.parse_args(["--particles", "100", "--horizon", "12", "--heuristic", "off", "--device", "cpu",
                         "--clock", "lockstep", "--repulsion", "0.2"])
    cfg = config_from_args(args)
    assert (cfg.mppi.particles, cfg.mppi.horizon, cfg.mppi.heuristic.enabled) == (100, 12, False)
    assert cfg.clock == "lockstep" and cfg.device == "cpu" and cfg.mppi.heuristic.repulsion == 0.2
    assert config_from_args(p.parse_args([])).mppi == MppiConfig()
    rolled = config_from_args(p.parse_args(["--heuristic-evaluation", "rollout", "--heuristic-fraction", "0.5"]))
    assert (rolled.mppi.heuristic.evaluation, rolled.mppi.heuristic.fraction) == ("rollout", 0.5)
    assert config_from_args(p.parse_args(["--no-stage-sync"])).mppi.stage_sync is False
    assert config_from_args(p.parse_args(["--obstacle-prediction", "0.3"])).mppi.obstacle_prediction == 0.3
    assert config_from_args(p.parse_args(["--heuristic-lookahead", "0.3"])).mppi.heuristic.lookahead == 0.3
    assert config_from_args(p.parse_args(["--fixed-samples"])).mppi.fixed_samples is True
    assert config_from_args(p.parse_args(["--rollout-impl", "torch"])).mppi.rollout_impl == "torch"
    assert config_from_args(p.parse_args(["--self-distance-impl", "warp"])).mppi.self_distance_impl == "warp"
    assert config_from_args(p.parse_args(["--min-std", "0.02"])).mppi.min_std == 0.02
    assert config_from_args(p.parse_args(["--precision-std", "0.1"])).mppi.precision_std == 0.1
    assert config_from_args(p.parse_args(["--no-self-collision"])).mppi.cost.self_collision == 0.0
    own = config_from_args(p.parse_args(["--self-collision-weight", "50", "--self-collision-margin", "0.03"])).mppi.cost
    assert (own.self_collision, own.self_collision_margin) == (50.0, 0.03)
    with pytest.raises(SystemExit):
        p.parse_args(["--heuristic", "maybe"])


def test_knot_noise_has_unit_variance_per_step():
    """Each step's noise is a blend of knot draws: rows of unit norm, so Var(u_h) = σ_h²."""
    from idf.control.mppi import _interpolation_matrix

    for H, k in [(30, 8), (20, 5), (7, 7), (30, 2)]:
        M = _interpolation_matrix(H, k)
        np.testing.assert_allclose((M * M).sum(1), 1.0, atol=1e-12)


def test_uninformative_weights_keep_sigma(robot):
    """Equal weights carry no information: the covariance update must leave σ where it is (with
    the blend's variance ½ midway between knots it shrank σ every iteration, to ≈ 0.7 here)."""
    cfg = MppiConfig(particles=1000, horizon=30, temperature=1e12, relative_temperature=False,
                     rollout_impl="torch", brake_particle=False, null_fraction=0.0)
    m = Mppi(robot, config=cfg)
    q = (robot.lower + robot.upper) / 2
    goal = robot.ee_pose(q)[:3, 3]
    for _ in range(30):
        m.step(q, np.zeros(7), goal)
    assert float(m.std.min()) > 0.9 * cfg.init_std


def test_sigma_floor_drops_to_precision_std_at_the_goal(robot):
    """σ's floor is ``precision_std`` at the goal and ``min_std`` from ``precision_radius`` on: at
    rest on the goal the adapted σ goes below min_std (never below precision_std); 30 cm away it
    never goes below min_std."""
    cfg = MppiConfig(particles=200, horizon=20, rollout_impl="torch")
    q = Q_HOME.copy()
    at_goal = Mppi(robot, config=cfg)
    for _ in range(60):
        at_goal.step(q, np.zeros(7), robot.ee_pose(q), elapsed=0.02)
    assert cfg.precision_std - 1e-6 <= float(at_goal.std.min()) < cfg.min_std
    far = Mppi(robot, config=cfg)
    goal = robot.ee_pose(q)
    goal[:3, 3] += [0.0, 0.3, 0.0]
    for _ in range(60):
        far.step(q, np.zeros(7), goal, elapsed=0.02)
    assert float(far.std.min()) >= cfg.min_std - 1e-6
    for bad in ({"precision_std": -0.1}, {"precision_std": 0.0}, {"precision_radius": 0.0}):
        with pytest.raises(ConfigError):
            replace(cfg, **bad)


def test_mppi_settles_the_last_centimetres_from_rest(robot):
    """From rest 1.5 cm off the goal (σ already adapted down at rest): within 5 mm in ≤ 150
    iterations of 20 ms. With σ floored at min_std everywhere the mean creeps (8 mm short after
    150, session 17) — the failure that left fig2 trials 1–2 cm short of the goal for 15 s."""
    m = Mppi(robot, config=MppiConfig())
    for _ in range(40):  # hold still on a goal first: σ adapts down to its floor there
        m.step(Q_HOME, np.zeros(7), robot.ee_pose(Q_HOME), elapsed=0.02)
    goal = robot.ee_pose(Q_HOME)
    goal[:3, 3] += [0.0, 0.015, 0.0]
    q, qd = Q_HOME.copy(), np.zeros(7)
    for it in range(150):
        step = m.step(q, qd, goal, elapsed=0.02)
        q, qd = simulate(q, qd, step.action, 0.02, robot.velocity_limits)
        err = np.linalg.norm(robot.ee_pose(q)[:3, 3] - goal[:3, 3])
        if err < 0.005:
            break
    assert err < 0.005, f"{err * 1e3:.1f} mm short after {it + 1} iterations"
